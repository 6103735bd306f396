"""Worker-side OpenSim tasks for :mod:`nmsm.jmp` (runs in the OpenSim worker only).

- :func:`inverse_kinematics`: OpenSim's inverse kinematics (``InverseKinematicsSolver``,
  the solver inside ``InverseKinematicsTool``: weighted marker tracking, couplers enforced,
  given accuracy) on a .trc file; returns per-frame, per-marker errors (m) and the poses.
- :func:`inverse_kinematics_with_frames`: the same after changing joint frames of an
  in-memory model (the inner loop of the nested baseline in bench/jmp.py).
- :func:`write_personalized_model`: a copy of the .osim with scaled bodies, new joint frame
  offsets/orientations and marker locations, reloaded to check OpenSim accepts it.

Its check, ``InverseKinematicsTool`` itself on a setup file, is the oracle
:func:`nmsm._opensim.oracles.jmp.run_inverse_kinematics_tool`. This module imports
opensim and never casadi (see :mod:`nmsm._opensim`).
"""
from __future__ import annotations

import math
import os

import numpy as np
import opensim

from ..errors import DataError, ModelError, OpenSimError
from .core import write_model  # (importing core switches the OpenSim log file off)


def _geometry_path(model_path):
    """Let OpenSim find the meshes of a model copied away from its Geometry folder."""
    folder = os.path.join(os.path.dirname(os.path.abspath(str(model_path))), "Geometry")
    if os.path.isdir(folder) and folder not in _GEOMETRY:
        opensim.ModelVisualizer.addDirToGeometrySearchPaths(folder)
        _GEOMETRY.add(folder)


_GEOMETRY: set = set()


def _marker_table(trc_path, marker_names):
    """OpenSim's reading of the .trc restricted to ``marker_names`` (metres)."""
    try:
        table = opensim.TimeSeriesTableVec3(os.path.abspath(str(trc_path)))
    except Exception as exc:
        raise DataError(f"{trc_path}: OpenSim could not read the marker file: {exc}") from None
    labels = list(table.getColumnLabels())
    missing = [m for m in marker_names if m not in labels]
    if missing:
        raise DataError(f"{trc_path}: markers {missing} are not in the file")
    units = table.getTableMetaDataAsString("Units") if table.hasTableMetaDataKey("Units") else "m"
    scale = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}.get(units.strip().lower())
    if scale is None:
        raise DataError(f"{trc_path}: unknown Units '{units}'")
    for name in labels:
        if name not in marker_names:
            table.removeColumn(name)
    if scale != 1.0:
        for i in range(table.getNumRows()):
            row = table.updRowAtIndex(i)
            for k in range(row.size()):
                v = row[k]
                row[k] = opensim.Vec3(v[0] * scale, v[1] * scale, v[2] * scale)
    if table.hasTableMetaDataKey("Units"):
        table.removeTableMetaDataKey("Units")
    table.addTableMetaDataString("Units", "m")
    return table


def inverse_kinematics(model_path, trc_path, marker_weights, time_range=None, accuracy=1e-5,
                       frame_step=1):
    """OpenSim inverse kinematics of a marker trial.

    ``marker_weights``: {marker: weight} (markers with weight > 0 are tracked, as the
    ``apply``/``weight`` entries of an IK setup file); ``time_range`` (s, inclusive) or all
    frames; every ``frame_step``-th frame. Returns dict(time (n,), marker_names,
    errors (n, n_markers) distances model-experiment in m, coordinate_names,
    q (n, n_coords) SI units).
    """
    model_path = os.path.abspath(str(model_path))
    if not os.path.isfile(model_path):
        raise ModelError(f"{model_path}: model file not found")
    _geometry_path(model_path)
    model = opensim.Model(model_path)  # private copy: the solver changes the state
    state = model.initSystem()
    return _solve_ik(model, state, model_path, trc_path, marker_weights, time_range,
                     accuracy, frame_step)


def _solve_ik(model, state, model_path, trc_path, marker_weights, time_range, accuracy,
              frame_step):
    mset = model.getMarkerSet()
    names = [m for m, w in marker_weights.items() if float(w) > 0]
    unknown = [m for m in names if not mset.contains(m)]
    if unknown:
        raise ModelError(f"{model_path}: markers {unknown} are not in the model")
    if not names:
        raise DataError(f"{trc_path}: no marker has a positive weight")
    table = _marker_table(trc_path, names)
    times = np.array(table.getIndependentColumn())
    keep = np.ones(times.size, bool)
    if time_range is not None:
        t0, t1 = float(time_range[0]), float(time_range[1])
        keep = (times >= t0 - 1e-9) & (times <= t1 + 1e-9)
    index = np.flatnonzero(keep)[::max(1, int(frame_step))]
    if index.size == 0:
        raise DataError(f"{trc_path}: no frame in time range {time_range}")
    weights = opensim.SetMarkerWeights()
    for m in names:
        weights.cloneAndAppend(opensim.MarkerWeight(m, float(marker_weights[m])))
    reference = opensim.MarkersReference(table, weights)
    coords = opensim.SimTKArrayCoordinateReference()
    solver = opensim.InverseKinematicsSolver(model, reference, coords, math.inf)
    solver.setAccuracy(float(accuracy))
    cset = model.getCoordinateSet()
    coordinate_names = [cset.get(i).getName() for i in range(cset.getSize())]
    order = None
    errors = np.empty((index.size, len(names)))
    q = np.empty((index.size, len(coordinate_names)))
    try:
        for k, i in enumerate(index):
            state.setTime(float(times[i]))
            if k == 0:
                solver.assemble(state)
            else:
                solver.track(state)
            if order is None:
                n = solver.getNumMarkersInUse()
                order = [names.index(solver.getMarkerNameForIndex(j)) for j in range(n)]
                if sorted(order) != list(range(len(names))):
                    raise OpenSimError(f"{trc_path}: IK uses markers "
                                       f"{[solver.getMarkerNameForIndex(j) for j in range(n)]}, "
                                       f"expected {names}")
            err = opensim.SimTKArrayDouble()
            solver.computeCurrentMarkerErrors(err)
            for j, col in enumerate(order):
                errors[k, col] = err.getElt(j)
            for c in range(len(coordinate_names)):
                q[k, c] = cset.get(c).getValue(state)
    except RuntimeError as exc:
        raise OpenSimError(f"{trc_path}: OpenSim IK failed at t={times[i]:.3f} s: {exc}") from None
    return dict(time=times[index], marker_names=names, errors=errors,
                coordinate_names=coordinate_names, q=q)


_NESTED: dict = {}


def inverse_kinematics_with_frames(model_path, trc_path, marker_weights, joint_frames,
                                   time_range=None, accuracy=1e-5, frame_step=1):
    """OpenSim IK after setting joint frame offsets in memory (the nested JMP baseline).

    ``joint_frames`` as in :func:`write_personalized_model`. The model is loaded once and
    re-initialized after each change, as a nested (IK inside least squares) method does.
    """
    model_path = os.path.abspath(str(model_path))
    if model_path not in _NESTED:
        _geometry_path(model_path)
        _NESTED[model_path] = opensim.Model(model_path)
    model = _NESTED[model_path]
    _set_frames(model, joint_frames, model_path)
    state = model.initSystem()
    return _solve_ik(model, state, model_path, trc_path, marker_weights, time_range,
                     accuracy, frame_step)


def _set_frames(model, joint_frames, path):
    for jname, fields in (joint_frames or {}).items():
        if not model.getJointSet().contains(jname):
            raise ModelError(f"{path}: no joint named '{jname}'")
        j = model.updJointSet().get(jname)
        for key, value in fields.items():
            side, what = key.split("_")
            frame = _offset_frame(j, side)
            v = opensim.Vec3(*[float(x) for x in value])
            if what == "translation":
                frame.set_translation(v)
            elif what == "orientation":
                frame.set_orientation(v)
            else:
                raise ModelError(f"joint '{jname}': unknown frame field '{key}'")


def _offset_frame(joint, side):
    target = (joint.getParentFrame() if side == "parent" else joint.getChildFrame()).getName()
    names = [joint.get_frames(m).getName() for m in range(joint.getPropertyByName("frames").size())]
    if target not in names:
        raise ModelError(f"joint '{joint.getName()}': its {side} frame is not an offset frame")
    return joint.upd_frames(names.index(target))


def write_personalized_model(path, out_path, joint_frames=None, marker_locations=None,
                             body_scales=None, name=None):
    """Write a copy of the model with personalized geometry; reload it to check it.

    ``body_scales``: {body: [sx, sy, sz]} applied first with OpenSim's ``Model.scale``
    (everything fixed on the body: joint frames, markers, muscle points, mass centre; mass
    kept). Then ``joint_frames``: {joint: {"parent_translation": [..] (m),
    "parent_orientation": [..] (rad, body-fixed XYZ), "child_translation", "child_orientation"}}
    and ``marker_locations``: {marker: [x, y, z] (m, parent frame)} set as final values.
    Returns dict(path, joint_frames, marker_locations) as read back from the written file.
    """
    _geometry_path(path)
    model = opensim.Model(os.path.abspath(str(path)))
    state = model.initSystem()
    if body_scales:
        scale_set = opensim.ScaleSet()
        for body, factors in body_scales.items():
            if not model.getBodySet().contains(body):
                raise ModelError(f"{path}: no body named '{body}'")
            s = opensim.Scale()
            s.setSegmentName(body)
            s.setScaleFactors(opensim.Vec3(*[float(x) for x in factors]))
            s.setApply(True)
            scale_set.cloneAndAppend(s)
        if not model.scale(state, scale_set, True):
            raise OpenSimError(f"{path}: OpenSim could not scale the model")
    _set_frames(model, joint_frames, path)
    for mname, loc in (marker_locations or {}).items():
        if not model.getMarkerSet().contains(mname):
            raise ModelError(f"{path}: no marker named '{mname}'")
        model.updMarkerSet().get(mname).set_location(opensim.Vec3(*[float(x) for x in loc]))
    if name:
        model.setName(str(name))
    model.finalizeConnections()
    model.initSystem()
    out_path = os.path.abspath(str(out_path))
    with write_model(model, out_path) as check:
        pass
    frames = {}
    for jname in (joint_frames or {}):
        j = check.getJointSet().get(jname)
        frames[jname] = {}
        for side in ("parent", "child"):
            f = _offset_frame(j, side)
            frames[jname][f"{side}_translation"] = [f.get_translation().get(k) for k in range(3)]
            frames[jname][f"{side}_orientation"] = [f.get_orientation().get(k) for k in range(3)]
    markers = {m: [check.getMarkerSet().get(m).get_location().get(k) for k in range(3)]
               for m in (marker_locations or {})}
    return dict(path=out_path, joint_frames=frames, marker_locations=markers)
