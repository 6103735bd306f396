"""Worker-side OpenSim tasks for foot-ground contact (runs in the OpenSim worker only).

- :func:`station_forces`: OpenSim 4.6's ``MeyerFregly2016Force`` evaluated on a station
  at controlled positions and velocities (a free body in an otherwise empty model) -- the
  oracle of :mod:`nmsm.contact`, also shown in the ground-contact chapter.
- :func:`write_contact_model`: a copy of a model with one ``MeyerFregly2016Force`` (and its
  ``Station``) per contact element; the file is reloaded to check that OpenSim accepts it.

The forces of such a model at given states: :func:`nmsm._opensim.oracles.contact.contact_stations`.
Never import casadi here (see :mod:`nmsm._opensim`).
"""
from __future__ import annotations

import os

import numpy as np
import opensim

from ..errors import ModelError
from .core import write_model  # (importing core switches the OpenSim log file off)

_PROPERTIES = ("stiffness", "dissipation", "spring_resting_length", "dynamic_friction",
               "viscous_friction", "latch_velocity")


def _set_properties(force, params):
    for name in _PROPERTIES:
        if name in params:
            getattr(force, f"set_{name}")(float(params[name]))


def station_forces(positions, velocities, params):
    """Force (N, ground frame) of one MeyerFregly2016Force on a station at each state.

    ``positions``, ``velocities``: (n, 3) station position (m) and velocity (m/s) in
    ground (y up). ``params``: dict with any of stiffness (N/m), dissipation (s/m),
    spring_resting_length (m), dynamic_friction, viscous_friction (s/m), latch_velocity (m/s).
    """
    positions = np.atleast_2d(np.asarray(positions, float))
    velocities = np.atleast_2d(np.asarray(velocities, float))
    model = opensim.Model()
    model.setGravity(opensim.Vec3(0, -9.81, 0))
    body = opensim.Body("point_body", 1.0, opensim.Vec3(0), opensim.Inertia(1e-3))
    model.addBody(body)
    joint = opensim.FreeJoint("free", model.getGround(), body)
    model.addJoint(joint)
    station = opensim.Station(body, opensim.Vec3(0))
    station.setName("contact_point")
    model.addComponent(station)
    force = opensim.MeyerFregly2016Force()
    force.setName("element")
    _set_properties(force, params)
    force.connectSocket_station(station)
    model.addForce(force)
    state = model.initSystem()
    coords = [joint.get_coordinates(i) for i in range(6)]  # 3 rotations, 3 translations
    out = np.zeros((len(positions), 3))
    for i, (p, v) in enumerate(zip(positions, velocities)):
        for k in range(3):
            coords[k].setValue(state, 0.0, False)
            coords[k].setSpeedValue(state, 0.0)
            coords[3 + k].setValue(state, float(p[k]), False)
            coords[3 + k].setSpeedValue(state, float(v[k]))
        model.realizeVelocity(state)
        f = force.getContactForceOnStation(state)
        out[i] = [f.get(0), f.get(1), f.get(2)]
    return out


def write_contact_model(model_path, out_path, elements, name_prefix="contact"):
    """Copy ``model_path`` to ``out_path`` with one MeyerFregly2016Force per element.

    ``elements``: list of dicts with ``name``, ``body``, ``location`` (3, m, body frame)
    and the properties of :func:`station_forces`. Returns the number of contact forces the
    reloaded file holds and its path.
    """
    model_path = os.path.abspath(str(model_path))
    out_path = os.path.abspath(str(out_path))
    model = opensim.Model(model_path)
    bodies = model.getBodySet()
    for e in elements:
        if not bodies.contains(e["body"]):
            raise ModelError(f"{model_path}: no body named '{e['body']}' for contact "
                             f"element '{e['name']}'")
        body = bodies.get(e["body"])
        station = opensim.Station(body, opensim.Vec3(*[float(x) for x in e["location"]]))
        station.setName(f"{name_prefix}_station_{e['name']}")
        model.addComponent(station)
        force = opensim.MeyerFregly2016Force()
        force.setName(f"{name_prefix}_{e['name']}")
        _set_properties(force, e)
        force.connectSocket_station(station)
        model.addForce(force)
    model.finalizeConnections()
    with write_model(model, out_path) as check:
        pass
    n = sum(1 for i in range(check.getForceSet().getSize())
            if check.getForceSet().get(i).getConcreteClassName() == "MeyerFregly2016Force")
    return {"path": out_path, "n_contact_forces": n}
