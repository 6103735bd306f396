"""Worker-side model edits: muscles copied from one OpenSim model into another
(:mod:`nmsm.trunk_muscles`).

Imports opensim, never casadi (see :mod:`nmsm._opensim`). :func:`transfer_muscles` checks
that the source model and the subject's generic (unscaled) model share the frames of the
bodies the muscles attach to, reads the subject's scale factors from its scaled meshes,
copies the muscles with their path points scaled into the subject's body frames and writes
the new model (checked by reloading it). :func:`path_points` reads a model's path points.
The oracle of the operating range (OpenSim's rigid-tendon fibre lengths) is
:mod:`nmsm._opensim.oracles.model_edit`. Units: m, N.
"""
from __future__ import annotations

import os

import numpy as np
import opensim

from ..errors import ModelError, OpenSimError
from .core import load, read_model, transform_matrix, vec3, write_model

opensim.Logger.removeFileSink()

#: Largest allowed difference of the frames compared between models (m; rotation entries).
FRAME_TOLERANCE = 1e-6


def _joint_between(model, path, parent, child):
    for joint in model.getJointSet():
        if (joint.getParentFrame().findBaseFrame().getName() == parent
                and joint.getChildFrame().findBaseFrame().getName() == child):
            return joint
    raise ModelError(f"{path}: no joint from body '{parent}' to body '{child}'")


def _offset(frame):
    """4x4 transform of a joint frame in its base (body) frame."""
    return transform_matrix(frame.findTransformInBaseFrame())


def _body(model, path, name):
    bodies = model.getBodySet()
    if not bodies.contains(name):
        raise ModelError(f"{path}: no body named '{name}'")
    return bodies.get(name)


def _mesh_scale(body, path):
    """The scale factors (3,) of the body's attached meshes (the Scale tool's record)."""
    factors = []
    for i in range(body.getPropertyByName("attached_geometry").size()):
        factors.append(vec3(body.get_attached_geometry(i).get_scale_factors()))
    if not factors:
        raise ModelError(f"{path}: body '{body.getName()}' has no attached geometry to read "
                         "its scale factors from")
    factors = np.array(factors)
    if np.ptp(factors, axis=0).max() > 1e-9:
        raise ModelError(f"{path}: the meshes of body '{body.getName()}' have different scale "
                         f"factors {factors.tolist()}")
    return factors[0]


def _point_bodies(muscle, path):
    """[(point name, body name, location)] of a muscle's path; refuses other point kinds."""
    out = []
    points = muscle.getGeometryPath().getPathPointSet()
    for i in range(points.getSize()):
        point = points.get(i)
        if point.getConcreteClassName() != "PathPoint":
            raise ModelError(f"{path}: muscle '{muscle.getName()}' point '{point.getName()}' is "
                             f"a {point.getConcreteClassName()}; only fixed PathPoints transfer")
        pp = opensim.PathPoint.safeDownCast(point)
        out.append((pp.getName(), pp.getParentFrame().findBaseFrame().getName(),
                    vec3(pp.get_location())))
    if muscle.getGeometryPath().getWrapSet().getSize():
        raise ModelError(f"{path}: muscle '{muscle.getName()}' wraps over objects; only "
                         "straight-line paths transfer")
    return out


def _length_at_zero(model, state, muscle_name, coordinates):
    for c in model.getCoordinateSet():
        c.setValue(state, 0.0 if c.getName() in coordinates else c.getDefaultValue(), False)
    model.realizePosition(state)
    return model.getMuscles().get(muscle_name).getLength(state)


def frame_checks(source_path, generic_path, parent="pelvis", child="torso"):
    """Compare the frames of ``parent`` and ``child`` between two models: the joint between
    them (its frames in both bodies), the bodies' centres of mass. Returns a dict of the
    largest differences (m) and ``ok``; a difference over :data:`FRAME_TOLERANCE` makes
    ``ok`` False."""
    source, _ = read_model(source_path, quiet=True)
    generic, _ = read_model(generic_path, quiet=True)
    js = _joint_between(source, source_path, parent, child)
    jg = _joint_between(generic, generic_path, parent, child)
    out = {"joint_source": js.getName(), "joint_generic": jg.getName()}
    out["joint_in_parent"] = float(np.abs(_offset(js.getParentFrame())
                                          - _offset(jg.getParentFrame())).max())
    out["joint_in_child"] = float(np.abs(_offset(js.getChildFrame())
                                         - _offset(jg.getChildFrame())).max())
    for name in (parent, child):
        out[f"{name}_mass_center"] = float(np.abs(
            np.subtract(vec3(_body(source, source_path, name).getMassCenter()),
                        vec3(_body(generic, generic_path, name).getMassCenter()))).max())
    out["joint_location_in_parent"] = _offset(jg.getParentFrame())[:3, 3].tolist()
    out["ok"] = all(v <= FRAME_TOLERANCE for k, v in out.items()
                    if k in ("joint_in_parent", "joint_in_child", f"{parent}_mass_center",
                             f"{child}_mass_center"))
    return out


def transfer_muscles(model_path, source_path, generic_path, muscle_names, out_path,
                     scale_coordinates=("lumbar_extension", "lumbar_bending",
                                        "lumbar_rotation"), groups=None):
    """Copy ``muscle_names`` from ``source_path`` into the scaled subject model
    ``model_path`` and write the result to ``out_path``.

    ``generic_path`` is the subject model before scaling: its frames of the bodies the
    muscles attach to must equal the source's (:func:`frame_checks`, else ModelError). Each
    path point keeps its body; its location is multiplied by that body's scale factors
    (read from the subject's meshes, and checked against the joint between the bodies:
    its location in the subject = scale x generic). Optimal fibre and tendon slack lengths
    are scaled by the ratio of path lengths subject / source with ``scale_coordinates`` at
    0 (what OpenSim's Scale tool does). ``groups`` ({group: [muscles]}) become ForceSet
    groups of the new model (the .osim groups nmsm's phases read). Returns {"checks",
    "scale_factors": {body: [3]}, "muscles": {name: {"points": [[point, body, source xyz, subject xyz]],
    "optimal_fiber_length", "tendon_slack_length", "max_isometric_force",
    "pennation_angle_at_optimal", "length_scale"}}}."""
    model_path, out_path = os.path.abspath(str(model_path)), os.path.abspath(str(out_path))
    source, source_state = read_model(source_path, quiet=True)
    model, _ = read_model(model_path, quiet=True)
    generic, _ = read_model(generic_path, quiet=True)
    muscle_names = list(muscle_names)
    existing = [n for n in muscle_names if model.getMuscles().contains(n)]
    if existing:
        raise ModelError(f"{model_path}: already has muscle(s) {', '.join(existing)}")
    missing = [n for n in muscle_names if not source.getMuscles().contains(n)]
    if missing:
        raise ModelError(f"{source_path}: no muscle(s) {', '.join(missing)}")
    records = {n: _point_bodies(source.getMuscles().get(n), source_path) for n in muscle_names}
    bodies = sorted({b for r in records.values() for _, b, _ in r})
    if len(bodies) != 2:
        raise ModelError(f"{source_path}: the muscles attach to bodies {bodies}; the transfer "
                         "handles muscles between two bodies (one joint)")
    parent, child = bodies
    try:
        _joint_between(source, source_path, parent, child)
    except ModelError:
        parent, child = child, parent
    checks = frame_checks(source_path, generic_path, parent, child)
    if not checks["ok"]:
        raise ModelError(f"{source_path} and {generic_path}: the frames of '{parent}' and "
                         f"'{child}' differ ({checks}); the path points cannot be copied")
    scale = {b: _mesh_scale(_body(model, model_path, b), model_path) for b in bodies}
    joint_subject = _offset(_joint_between(model, model_path, parent, child).getParentFrame())
    joint_generic = _offset(_joint_between(generic, generic_path, parent, child).getParentFrame())
    checks["joint_scaled"] = float(np.abs(joint_subject[:3, 3]
                                          - scale[parent] * joint_generic[:3, 3]).max())
    if checks["joint_scaled"] > FRAME_TOLERANCE:
        raise ModelError(f"{model_path}: the joint {parent}-{child} is not the generic one "
                         f"scaled by the mesh scale factors {scale[parent].tolist()} "
                         f"(difference {checks['joint_scaled']:.2e} m)")
    out = {"checks": checks, "scale_factors": {b: s.tolist() for b, s in scale.items()},
           "muscles": {}}
    added = []
    for name in muscle_names:
        # keep the clone itself: a down-cast pointer would leave it to the garbage collector
        muscle = source.getMuscles().get(name).clone()
        points = muscle.getGeometryPath().getPathPointSet()
        rows = []
        for i, (point, body, location) in enumerate(records[name]):
            new = (np.asarray(location) * scale[body]).tolist()
            opensim.PathPoint.safeDownCast(points.get(i)).set_location(opensim.Vec3(*new))
            rows.append([point, body, location, new])
        model.addForce(muscle)
        added.append(name)
        out["muscles"][name] = {"points": rows}
    force_set = model.updForceSet()
    present = {force_set.getGroup(i).getName() for i in range(force_set.getNumGroups())}
    for group, members in (groups or {}).items():
        if group in present:
            raise ModelError(f"{model_path}: already has a force group '{group}'")
        unknown = [m for m in members if m not in added]
        if unknown:
            raise ModelError(f"group '{group}': {', '.join(unknown)} not among the added muscles")
        force_set.addGroup(group)
        for member in members:
            force_set.addObjectToGroup(group, member)
    model.finalizeConnections()
    state = model.initSystem()
    for name in added:
        muscle = model.getMuscles().get(name)
        ratio = (_length_at_zero(model, state, name, scale_coordinates)
                 / _length_at_zero(source, source_state, name, scale_coordinates))
        muscle.setOptimalFiberLength(muscle.getOptimalFiberLength() * ratio)
        muscle.setTendonSlackLength(muscle.getTendonSlackLength() * ratio)
        out["muscles"][name].update(
            optimal_fiber_length=muscle.getOptimalFiberLength(),
            tendon_slack_length=muscle.getTendonSlackLength(),
            max_isometric_force=muscle.getMaxIsometricForce(),
            pennation_angle_at_optimal=muscle.getPennationAngleAtOptimalFiberLength(),
            length_scale=float(ratio))
    _write(model, out_path, added)
    return out


def _write(model, out_path, muscle_names):
    """Write ``model`` to ``out_path`` atomically, checking on reload that the muscles are
    there."""
    with write_model(model, out_path) as check:
        lost = [n for n in muscle_names if not check.getMuscles().contains(n)]
        if lost:
            raise OpenSimError(f"{out_path}: muscle(s) {', '.join(lost)} missing on reload")


def path_points(path, muscle_names):
    """{muscle: [[point, body, [x, y, z]]]} of fixed-point muscle paths (m, body frame)."""
    model, _ = load(path)
    muscles = model.getMuscles()
    out = {}
    for name in muscle_names:
        if not muscles.contains(name):
            raise ModelError(f"{path}: no muscle named '{name}'")
        out[name] = [list(r) for r in _point_bodies(muscles.get(name), path)]
    return out
