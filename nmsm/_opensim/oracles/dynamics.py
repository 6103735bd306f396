"""Oracles for :mod:`nmsm.dynamics` (runs in the OpenSim worker only; test and bench use).

- :func:`inverse_dynamics`: ``opensim.InverseDynamicsSolver`` on given states, with
  optional external loads (force at a ground point plus a free torque, all in ground),
  with every model force except gravity switched off; output in coordinate-set order.
- :func:`run_inverse_dynamics_tool` runs ``opensim.InverseDynamicsTool`` on a coordinates
  file and an ExternalLoads file and also returns the states and loads the tool used.
- kinematics with the coordinates set exactly as given, locked or not, on the force-free
  copy (no coupler is applied, unlike the core tasks ``marker_positions`` and
  ``body_transforms``, which fill NaN coupled coordinates): :func:`marker_positions`,
  :func:`body_transforms`, :func:`point_kinematics`, :func:`center_of_mass`;
  :func:`function_values` (a CustomJoint axis function and its derivatives),
  :func:`write_modified_model` (a copy with edited joint frames/markers) and
  :func:`timed_inverse_dynamics` for bench/dynamics.py.

InverseDynamicsSolver returns generalized forces in mobility (multibody-tree) order; the
tasks here map them to coordinate-set order. External loads enter through the solver's
applied-body-force overload: tau = solve(s, u') + [R(s, u', F) - R(s, u', 0)], where R is
the residual with only the given body forces applied (linear in F).

This module imports opensim and never casadi (see :mod:`nmsm._opensim`).
"""
from __future__ import annotations

import os
import shutil
import tempfile
import xml.etree.ElementTree as ET

import numpy as np
import opensim

from ...errors import DataError, ModelError, OpenSimError
from ..core import load, read_model, transform_matrix, vec3
from .io import read_table

_BARE: dict = {}


def _forces_off(model):
    forces = model.getForceSet()
    for i in range(forces.getSize()):
        forces.get(i).set_appliesForce(False)


def _bare(path):
    """A separate copy of the model with every force but gravity switched off."""
    path = os.path.abspath(str(path))
    if not os.path.isfile(path):
        raise ModelError(f"{path}: model file not found")
    key = (path, os.path.getmtime(path))
    if key not in _BARE:
        model, state = read_model(path, prepare=_forces_off)
        cset = model.getCoordinateSet()
        coords = [cset.get(i) for i in range(cset.getSize())]
        for c in coords:  # values are set exactly as given, locked or not
            c.setLocked(state, False)
        work = opensim.State(state)
        for k, c in enumerate(coords):
            c.setSpeedValue(work, float(k + 1))
        u = work.getU()
        u_to_coord = [int(round(u.get(k))) - 1 for k in range(u.size())]
        if sorted(u_to_coord) != list(range(len(coords))):
            raise ModelError(f"{path}: mobilities do not map one-to-one onto coordinates")
        _BARE[key] = (model, state, coords, u_to_coord)
    return _BARE[key]


def _set_state(model, state, coords, u_to_coord, q, u):
    for c, v in zip(coords, q):
        c.setValue(state, float(v), False)
    for c, v in zip(coords, u):
        c.setSpeedValue(state, float(v))
    model.realizeVelocity(state)


def inverse_dynamics(path, q, qdot, qddot, loads=None):
    """InverseDynamicsSolver generalized forces (n, n_coords), coordinate-set order.

    ``q``, ``qdot``, ``qddot``: (n, n_coords) in coordinate-set order (qdot are OpenSim's
    coordinate speeds u). ``loads``: list of dicts with ``body`` and (n, 3) arrays
    ``force`` (N), ``point`` (m) and ``torque`` (N m), all in ground. Only gravity and
    these loads act (all model forces are switched off); constraints are not applied.
    """
    model, state, coords, u_to_coord = _bare(path)
    q, qdot, qddot = (np.atleast_2d(np.asarray(a, dtype=float)) for a in (q, qdot, qddot))
    n, nc = q.shape
    if nc != len(coords) or qdot.shape != q.shape or qddot.shape != q.shape:
        raise DataError(f"{path}: states need {len(coords)} columns, got {q.shape}, "
                        f"{qdot.shape}, {qddot.shape}")
    solver = opensim.InverseDynamicsSolver(model)
    matter = model.getMatterSubsystem()
    nb = 1 + max([int(model.getBodySet().get(i).getMobilizedBodyIndex())
                  for i in range(model.getBodySet().getSize())] + [0])
    loads = list(loads or [])
    targets = []
    for ld in loads:
        name = ld["body"]
        if not model.getBodySet().contains(name):
            raise ModelError(f"{path}: external load on unknown body '{name}'")
        body = model.getBodySet().get(name)
        arrays = [np.atleast_2d(np.asarray(ld[k], dtype=float)) for k in ("force", "point", "torque")]
        for a in arrays:
            if a.shape != (n, 3):
                raise DataError(f"{path}: external load on '{name}' needs ({n}, 3) arrays")
        targets.append((body, int(body.getMobilizedBodyIndex()), arrays))
    out = np.empty((n, nc))
    zero_mob = opensim.Vector(len(coords), 0.0)
    for i in range(n):
        _set_state(model, state, coords, u_to_coord, q[i], qdot[i])
        udot = opensim.Vector(len(coords), 0.0)
        for k, ci in enumerate(u_to_coord):
            udot.set(k, float(qddot[i, ci]))
        tau = solver.solve(state, udot)
        res = np.array([tau.get(k) for k in range(tau.size())])
        if targets:
            body_forces = opensim.VectorOfSpatialVec(nb, opensim.SpatialVec(
                opensim.Vec3(0, 0, 0), opensim.Vec3(0, 0, 0)))
            none = opensim.VectorOfSpatialVec(nb, opensim.SpatialVec(
                opensim.Vec3(0, 0, 0), opensim.Vec3(0, 0, 0)))
            acc = {}
            for body, mbx, (force, point, torque) in targets:
                origin = np.array(vec3(body.getPositionInGround(state)))
                moment = torque[i] + np.cross(point[i] - origin, force[i])
                m0, f0 = acc.get(mbx, (np.zeros(3), np.zeros(3)))
                acc[mbx] = (m0 + moment, f0 + force[i])
            for mbx, (moment, force) in acc.items():
                body_forces.set(mbx, opensim.SpatialVec(opensim.Vec3(*moment), opensim.Vec3(*force)))
            with_f = solver.solve(state, udot, zero_mob, body_forces)
            without = solver.solve(state, udot, zero_mob, none)
            res += np.array([with_f.get(k) - without.get(k) for k in range(tau.size())])
        for k, ci in enumerate(u_to_coord):
            out[i, ci] = res[k]
    return out


def marker_positions(path, q):
    """Marker positions in ground (n, n_markers, 3) with coordinates set exactly as given."""
    model, state, coords, _ = _bare(path)
    q = np.atleast_2d(np.asarray(q, dtype=float))
    mset = model.getMarkerSet()
    markers = [mset.get(i) for i in range(mset.getSize())]
    out = np.empty((q.shape[0], len(markers), 3))
    for i, row in enumerate(q):
        for c, v in zip(coords, row):
            c.setValue(state, float(v), False)
        model.realizePosition(state)
        for j, m in enumerate(markers):
            out[i, j] = vec3(m.getLocationInGround(state))
    return out


def function_values(path, joint, axis, x):
    """Value, first and second derivative of a CustomJoint transform-axis function at x."""
    model, _state = load(path)
    j = opensim.CustomJoint.safeDownCast(model.getJointSet().get(joint))
    fn = j.getSpatialTransform().getTransformAxis(int(axis)).get_function()
    out = []
    for v in np.asarray(x, dtype=float):
        arg = opensim.Vector(1, float(v))
        d1 = opensim.StdVectorInt()
        d1.append(0)
        d2 = opensim.StdVectorInt()
        d2.append(0)
        d2.append(0)
        out.append((fn.calcValue(arg), fn.calcDerivative(d1, arg), fn.calcDerivative(d2, arg)))
    return np.array(out)


def run_inverse_dynamics_tool(path, coordinates_file, external_loads_file=None,
                              loads_data_file=None, lowpass_cutoff=-1.0):
    """Run OpenSim's InverseDynamicsTool; return its output and the states it used.

    Returns dict with ``labels`` (output columns), ``time`` (n,), ``generalized_forces``
    (n, n_coords) in coordinate-set order, ``q``/``qdot``/``qddot`` (n, n_coords) taken
    from the tool's own quintic GCV splines of the (radian, optionally low-pass filtered)
    coordinates, and ``loads`` (per ExternalForce: body, force, point, torque in ground
    evaluated by OpenSim at each time), and ``spline_time``/``spline_data``: the samples the
    splines were fitted to (radians; padded and filtered when ``lowpass_cutoff >= 0``).
    All model forces are excluded except gravity and the external loads.
    """
    path = os.path.abspath(str(path))
    model, state, coords, _ = _bare(path)
    names = [c.getName() for c in coords]
    tmp = tempfile.mkdtemp(prefix="nmsm_id_")
    try:
        tool = opensim.InverseDynamicsTool()
        tool.setModelFileName(path)
        tool.setCoordinatesFileName(os.path.abspath(str(coordinates_file)))
        tool.setLowpassCutoffFrequency(float(lowpass_cutoff))
        sto = opensim.Storage(os.path.abspath(str(coordinates_file)))
        tool.setStartTime(sto.getFirstTime())
        tool.setEndTime(sto.getLastTime())
        excluded = opensim.ArrayStr()
        excluded.append("Muscles")
        excluded.append("Actuators")
        tool.setExcludedForces(excluded)
        if external_loads_file is not None:
            tree = ET.parse(str(external_loads_file))
            datafile = tree.getroot().find(".//ExternalLoads/datafile")
            if datafile is None:
                raise DataError(f"{external_loads_file}: no <datafile> in ExternalLoads")
            datafile.text = os.path.abspath(str(loads_data_file))
            xml_path = os.path.join(tmp, "external_loads.xml")
            tree.write(xml_path)
            tool.setExternalLoadsFileName(xml_path)
        tool.setResultsDir(tmp)
        tool.setOutputGenForceFileName("id.sto")
        cwd = os.getcwd()
        try:
            ok = tool.run()
        except Exception as exc:
            raise OpenSimError(f"{coordinates_file}: InverseDynamicsTool failed: {exc}") from None
        finally:
            os.chdir(cwd)
        if not ok:
            raise OpenSimError(f"{coordinates_file}: InverseDynamicsTool reported failure")
        labels, time, data, _ = read_table(os.path.join(tmp, "id.sto"))
        # The tool's states: same preprocessing and the same GCV splines.
        if sto.isInDegrees():
            model.getSimbodyEngine().convertDegreesToRadians(sto)
        if lowpass_cutoff >= 0:
            sto.pad(sto.getSize() // 2)
            sto.lowpassIIR(float(lowpass_cutoff))
        sto_labels = sto.getColumnLabels()
        labels_sto = [sto_labels.get(i) for i in range(sto_labels.getSize())]
        padded_time = np.array([sto.getStateVector(i).getTime() for i in range(sto.getSize())])
        padded = np.full((len(padded_time), len(names)), np.nan)
        for k, c in enumerate(coords):
            if c.getName() in labels_sto:
                col = labels_sto.index(c.getName()) - 1
                padded[:, k] = [sto.getStateVector(i).getData().get(col)
                                for i in range(sto.getSize())]
        splines = opensim.GCVSplineSet(5, sto)
        q = np.empty((len(time), len(names)))
        qd, qdd = np.empty_like(q), np.empty_like(q)
        for k, c in enumerate(coords):
            if splines.contains(c.getName()):
                idx = splines.getIndex(c.getName())
                for i, t in enumerate(time):
                    q[i, k] = splines.evaluate(idx, 0, t)
                    qd[i, k] = splines.evaluate(idx, 1, t)
                    qdd[i, k] = splines.evaluate(idx, 2, t)
            else:
                q[:, k], qd[:, k], qdd[:, k] = c.getDefaultValue(), 0.0, 0.0
        loads = []
        if external_loads_file is not None:
            ext = opensim.ExternalLoads(xml_path, True)
            host = opensim.Model(path)
            ldata = opensim.Storage(os.path.abspath(str(loads_data_file)))
            forces = []
            for i in range(ext.getSize()):
                ef = ext.get(i).clone()
                ef.setDataSource(ldata)
                host.addForce(ef)
                forces.append(ef)
            host.initSystem()
            for ef in forces:
                if ef.get_force_expressed_in_body() != "ground" or \
                        ef.get_point_expressed_in_body() != "ground":
                    raise DataError(f"{external_loads_file}: ExternalForce '{ef.getName()}' "
                                    "must express force and point in ground")
                loads.append(dict(
                    body=ef.get_applied_to_body(),
                    force=np.array([vec3(ef.getForceAtTime(t)) for t in time]),
                    point=np.array([vec3(ef.getPointAtTime(t)) for t in time]),
                    torque=np.array([vec3(ef.getTorqueAtTime(t)) for t in time]),
                ))
        tool_names = [lab.rsplit("_", 1)[0] for lab in labels]
        gen = np.full((len(time), len(names)), np.nan)
        for j, n in enumerate(tool_names):
            if n not in names:
                raise DataError(f"{path}: ID output column '{labels[j]}' matches no coordinate")
            gen[:, names.index(n)] = data[:, j]
        return dict(labels=list(labels), time=np.asarray(time), generalized_forces=gen,
                    q=q, qdot=qd, qddot=qdd, loads=loads, spline_time=padded_time,
                    spline_data=padded)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def point_kinematics(path, body, point, q, u):
    """Position and velocity in ground of a point fixed on ``body`` (body frame, m)."""
    model, state, coords, u_to_coord = _bare(path)
    q, u = np.atleast_2d(q), np.atleast_2d(u)
    b = model.getBodySet().get(body)
    station = opensim.Vec3(*[float(x) for x in point])
    pos, vel = np.empty((len(q), 3)), np.empty((len(q), 3))
    for i in range(len(q)):
        _set_state(model, state, coords, u_to_coord, q[i], u[i])
        pos[i] = vec3(b.findStationLocationInGround(state, station))
        vel[i] = vec3(b.findStationVelocityInGround(state, station))
    return pos, vel


def center_of_mass(path, q, u):
    """Whole-body centre of mass position and velocity in ground (m, m/s)."""
    model, state, coords, u_to_coord = _bare(path)
    q, u = np.atleast_2d(q), np.atleast_2d(u)
    pos, vel = np.empty((len(q), 3)), np.empty((len(q), 3))
    for i in range(len(q)):
        _set_state(model, state, coords, u_to_coord, q[i], u[i])
        pos[i] = vec3(model.calcMassCenterPosition(state))
        vel[i] = vec3(model.calcMassCenterVelocity(state))
    return pos, vel


def body_transforms(path, q):
    """Body frames in ground (n, n_bodies, 4, 4), coordinates set exactly as given."""
    model, state, coords, _ = _bare(path)
    q = np.atleast_2d(np.asarray(q, dtype=float))
    bset = model.getBodySet()
    out = np.zeros((len(q), bset.getSize(), 4, 4))
    out[:, :, 3, 3] = 1.0
    for i, row in enumerate(q):
        for c, v in zip(coords, row):
            c.setValue(state, float(v), False)
        model.realizePosition(state)
        for j in range(bset.getSize()):
            out[i, j] = transform_matrix(bset.get(j).getTransformInGround(state))
    return out


def write_modified_model(path, out_path, joint_offsets=None, marker_locations=None):
    """Copy a model with changed joint frame offsets and marker locations (test oracle).

    ``joint_offsets``: {joint: {"parent_translation": [..], "parent_orientation": [..],
    "child_translation": [..], "child_orientation": [..]}} (any subset);
    ``marker_locations``: {marker: [x, y, z]} in the marker's parent frame.
    """
    model = opensim.Model(os.path.abspath(str(path)))
    for jname, fields in (joint_offsets or {}).items():
        j = model.updJointSet().get(jname)
        for key, value in fields.items():
            side, what = key.split("_")
            target = (j.getParentFrame() if side == "parent" else j.getChildFrame()).getName()
            k = [j.get_frames(m).getName() for m in range(j.getPropertyByName("frames").size())].index(target)
            frame = j.upd_frames(k)
            v = opensim.Vec3(*[float(x) for x in value])
            if what == "translation":
                frame.set_translation(v)
            else:
                frame.set_orientation(v)
    for mname, loc in (marker_locations or {}).items():
        model.updMarkerSet().get(mname).set_location(opensim.Vec3(*[float(x) for x in loc]))
    model.finalizeConnections()
    model.initSystem()
    model.printToXML(os.path.abspath(str(out_path)))
    return os.path.abspath(str(out_path))


def timed_inverse_dynamics(path, q, qdot, qddot, loads=None):
    """:func:`inverse_dynamics` plus its wall time in the worker (s), for benchmarks."""
    import time

    _bare(path)
    start = time.perf_counter()
    out = inverse_dynamics(path, q, qdot, qddot, loads)
    return out, time.perf_counter() - start
