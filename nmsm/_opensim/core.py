"""Core OpenSim tasks of the worker: a model's names and properties and its geometry in batch.

Runs only in the OpenSim worker (see :mod:`nmsm._opensim`); imports opensim, never
casadi. Tasks: :func:`model_info`, :func:`coupled_pose`, :func:`marker_positions`,
:func:`body_transforms`, :func:`muscle_geometry` (``computeMomentArm``),
:func:`muscle_lengths_fd` (moment arms by finite differences of path lengths),
:func:`spanned_coordinates`, :func:`version`. Also the helpers the other task modules
share: :func:`read_model` (one fresh model), :func:`write_model` (atomic, reloaded), :func:`load` (models cached per path and
modification time),
:func:`enforced_couplers`, :func:`pose_setter`, :func:`transform_matrix`, :func:`vec3`. Importing this module switches OpenSim's log file off and its console
log to warnings.

Coordinate arrays ``q`` always hold *every* model coordinate, in OpenSim's coordinate-set
order, SI units (rad, m). A NaN in the column of a coupled (dependent) coordinate means
"compute it from its CoordinateCouplerConstraint".
"""
from __future__ import annotations

import os
import tempfile

import numpy as np
import opensim

from ..errors import DataError, ModelError, OpenSimError

opensim.Logger.removeFileSink()
opensim.Logger.setLevelString("Warn")

_CACHE: dict = {}


def read_model(path, *, quiet=False, prepare=None, initialize=True):
    """A fresh (uncached) ``(model, state)`` of the .osim file ``path`` (``state`` None
    without ``initialize``); ModelError naming the file when it is missing or OpenSim
    cannot read it. ``quiet``: OpenSim logs only errors while reading (mesh files need not
    be next to a model copy); ``prepare(model)`` runs before ``initSystem``."""
    path = os.path.abspath(str(path))
    if not os.path.isfile(path):
        raise ModelError(f"{path}: model file not found")
    cwd = os.getcwd()
    if quiet:
        opensim.Logger.setLevelString("Error")
    try:
        model = opensim.Model(path)
        if prepare is not None:
            prepare(model)
        state = model.initSystem() if initialize else None
    except Exception as exc:  # OpenSim raises RuntimeError with its own text
        raise ModelError(f"{path}: OpenSim could not load the model: {exc}") from None
    finally:
        os.chdir(cwd)
        if quiet:
            opensim.Logger.setLevelString("Warn")
    return model, state


def write_model(model, out_path):
    """Print ``model`` to ``out_path`` atomically, as ``with write_model(model, path) as
    check:``: the file is written next to ``out_path`` under a temporary name (the
    permissions of any new file) and reloaded by OpenSim (quietly: meshes need not be next
    to it) as ``check``; the block inspects ``check`` and raises to refuse; the file is
    renamed into place when the block ends without an exception and removed otherwise.
    OpenSimError naming ``out_path`` when the written model does not load."""
    return _ModelWriter(model, os.path.abspath(str(out_path)))


class _ModelWriter:
    """Context manager behind :func:`write_model`."""

    def __init__(self, model, out_path):
        self.model, self.out_path = model, out_path

    def __enter__(self):
        folder = os.path.dirname(self.out_path)
        os.makedirs(folder, exist_ok=True)
        fd, self.tmp = tempfile.mkstemp(prefix=".nmsm_", suffix=".osim", dir=folder)
        os.close(fd)
        try:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(self.tmp, 0o666 & ~umask)  # mkstemp's 0600 is for secrets, not models
            self.model.printToXML(self.tmp)  # geometry is looked up in the original's folder
            try:
                return read_model(self.tmp, quiet=True)[0]
            except ModelError as exc:
                raise OpenSimError(f"{self.out_path}: OpenSim cannot load the written model "
                                   f"({exc})") from None
        except BaseException:
            self._remove()
            raise

    def __exit__(self, kind, value, traceback):
        if kind is None:
            os.replace(self.tmp, self.out_path)
        else:
            self._remove()
        return False

    def _remove(self):
        try:
            os.remove(self.tmp)
        except FileNotFoundError:
            pass


def load(path):
    """Return ``(model, state)`` for ``path``, loading and initializing it once (cached per
    path and modification time)."""
    path = os.path.abspath(str(path))
    if not os.path.isfile(path):
        raise ModelError(f"{path}: model file not found")
    key = (path, os.path.getmtime(path))
    if key not in _CACHE:
        _CACHE[key] = read_model(path)
    return _CACHE[key]


def enforced_couplers(model):
    """List of (dependent name, [independent names], opensim Function) for enforced couplers."""
    out = []
    cs = model.getConstraintSet()
    for i in range(cs.getSize()):
        c = cs.get(i)
        if c.getConcreteClassName() != "CoordinateCouplerConstraint":
            continue
        cc = opensim.CoordinateCouplerConstraint.safeDownCast(c)
        if not cc.get_isEnforced():
            continue
        names = cc.getIndependentCoordinateNames()
        indep = [names.get(k) for k in range(names.getSize())]
        out.append((cc.getDependentCoordinateName(), indep, cc.getFunction()))
    return out


def _eval_function(fn, values):
    if len(values) == 1:
        return fn.calcValue(opensim.Vector(1, float(values[0])))
    v = opensim.Vector(len(values), 0.0)
    for k, x in enumerate(values):
        v.set(k, float(x))
    return fn.calcValue(v)


def model_info(path):
    """Names and properties of a model's coordinates, bodies, markers, muscles, couplers."""
    model, state = load(path)
    coords = []
    cset = model.getCoordinateSet()
    for i in range(cset.getSize()):
        c = cset.get(i)
        coords.append(
            dict(
                name=c.getName(),
                joint=c.getJoint().getName(),
                motion_type={1: "rotational", 2: "translational", 3: "coupled"}.get(
                    int(c.getMotionType()), "unknown"
                ),
                range=(c.getRangeMin(), c.getRangeMax()),
                default_value=c.getDefaultValue(),
                locked=bool(c.getDefaultLocked()),
                clamped=bool(c.getDefaultClamped()),
            )
        )
    bodies = []
    bset = model.getBodySet()
    for i in range(bset.getSize()):
        b = bset.get(i)
        inertia = b.getInertia()
        mom, prod = inertia.getMoments(), inertia.getProducts()
        bodies.append(
            dict(
                name=b.getName(),
                mass=b.getMass(),
                mass_center=[b.getMassCenter().get(k) for k in range(3)],
                inertia=[mom.get(0), mom.get(1), mom.get(2), prod.get(0), prod.get(1), prod.get(2)],
            )
        )
    markers = []
    mset = model.getMarkerSet()
    for i in range(mset.getSize()):
        m = mset.get(i)
        loc = m.get_location()
        markers.append(
            dict(
                name=m.getName(),
                body=m.getParentFrame().findBaseFrame().getName(),
                location=[loc.get(k) for k in range(3)],
            )
        )
    muscles = []
    muscle_set = model.getMuscles()
    for i in range(muscle_set.getSize()):
        m = muscle_set.get(i)
        muscles.append(
            dict(
                name=m.getName(),
                type=m.getConcreteClassName(),
                max_isometric_force=m.getMaxIsometricForce(),
                optimal_fiber_length=m.getOptimalFiberLength(),
                tendon_slack_length=m.getTendonSlackLength(),
                pennation_angle_at_optimal=m.getPennationAngleAtOptimalFiberLength(),
                max_contraction_velocity=m.getMaxContractionVelocity(),
            )
        )
    couplers = [
        dict(dependent=dep, independent=ind, function=fn.getConcreteClassName())
        for dep, ind, fn in enforced_couplers(model)
    ]
    g = model.getGravity()
    return dict(
        path=os.path.abspath(str(path)),
        name=model.getName(),
        coordinates=coords,
        bodies=bodies,
        markers=markers,
        muscles=muscles,
        couplers=couplers,
        gravity=[g.get(0), g.get(1), g.get(2)],
    )


def pose_setter(model):
    """Return f(state, q_row) that sets every coordinate (coupled ones from their coupler)."""
    cset = model.getCoordinateSet()
    names = [cset.get(i).getName() for i in range(cset.getSize())]
    index = {n: i for i, n in enumerate(names)}
    couplers = [(index[d], [index[n] for n in ind], fn) for d, ind, fn in enforced_couplers(model)]
    coords = [cset.get(i) for i in range(len(names))]

    def set_pose(state, row):
        row = np.array(row, dtype=float)
        if row.shape != (len(names),):
            raise DataError(
                f"a pose needs {len(names)} coordinate values (OpenSim order), got {row.shape}"
            )
        for dep, ind, fn in couplers:
            if np.isnan(row[dep]):
                row[dep] = _eval_function(fn, row[ind])
        if np.isnan(row).any():
            bad = names[int(np.flatnonzero(np.isnan(row))[0])]
            raise DataError(f"coordinate '{bad}' is NaN in a pose")
        for c, v in zip(coords, row):
            if c.getLocked(state):
                # honour the given value: a locked coordinate refuses setValue (with a
                # warning per call); unlock, set, and lock it again at that value
                c.setLocked(state, False)
                c.setValue(state, float(v), False)
                c.setLocked(state, True)
            else:
                c.setValue(state, float(v), False)
        return row

    return names, set_pose


def coupled_pose(path, q):
    """Fill NaN dependent-coordinate columns of ``q`` (n, n_coords) from their couplers."""
    model, state = load(path)
    _, set_pose = pose_setter(model)
    q = np.atleast_2d(np.asarray(q, dtype=float))
    return np.array([set_pose(state, row) for row in q])


def named_components(path, component_set, names, kind):
    """The components of an OpenSim set (markers, muscles ...) named ``names`` (all of the
    set's, in order, when None); ModelError naming the model file and the first unknown
    name, e.g. "no muscle named 'x'"."""
    if names is None:
        return [component_set.get(i) for i in range(component_set.getSize())]
    for n in names:
        if not component_set.contains(n):
            raise ModelError(f"{path}: no {kind} named '{n}'")
    return [component_set.get(n) for n in names]


def marker_positions(path, q, marker_names=None):
    """Marker positions in ground, shape (n_poses, n_markers, 3), metres."""
    model, state = load(path)
    names, set_pose = pose_setter(model)
    markers = named_components(path, model.getMarkerSet(), marker_names, "marker")
    q = np.atleast_2d(np.asarray(q, dtype=float))
    out = np.empty((q.shape[0], len(markers), 3))
    for i, row in enumerate(q):
        set_pose(state, row)
        model.realizePosition(state)
        for j, m in enumerate(markers):
            p = m.getLocationInGround(state)
            out[i, j] = (p.get(0), p.get(1), p.get(2))
    return out


def body_transforms(path, q, body_names=None):
    """Body frames in ground: (n_poses, n_bodies, 4, 4) homogeneous transforms (m)."""
    model, state = load(path)
    _, set_pose = pose_setter(model)
    bset = model.getBodySet()
    if body_names is None:
        body_names = [bset.get(i).getName() for i in range(bset.getSize())]
    bodies = []
    for n in body_names:
        if n == "ground":
            bodies.append(model.getGround())
        elif bset.contains(n):
            bodies.append(bset.get(n))
        else:
            raise ModelError(f"{path}: no body named '{n}'")
    q = np.atleast_2d(np.asarray(q, dtype=float))
    out = np.zeros((q.shape[0], len(bodies), 4, 4))
    out[:, :, 3, 3] = 1.0
    for i, row in enumerate(q):
        set_pose(state, row)
        model.realizePosition(state)
        for j, b in enumerate(bodies):
            out[i, j] = transform_matrix(b.getTransformInGround(state))
    return out


def transform_matrix(transform) -> np.ndarray:
    """A SimTK Transform as a 4 x 4 homogeneous matrix (m)."""
    R, p = transform.R(), transform.p()
    out = np.eye(4)
    for r in range(3):
        for c in range(3):
            out[r, c] = R.get(r, c)
        out[r, 3] = p.get(r)
    return out


def vec3(v) -> list[float]:
    """A SimTK Vec3 as a list of three floats."""
    return [float(v.get(k)) for k in range(3)]


def muscle_geometry(path, q, muscle_names=None, coordinate_names=None):
    """Muscle-tendon lengths (n, n_muscles) in m and moment arms (n, n_muscles, n_coords) in m.

    Coupled coordinates are set from their couplers before each evaluation (with
    constraint enforcement off OpenSim would leave them stale).
    """
    model, state = load(path)
    names, set_pose = pose_setter(model)
    muscles = named_components(path, model.getMuscles(), muscle_names, "muscle")
    cset = model.getCoordinateSet()
    coordinate_names = list(coordinate_names or [])
    for n in coordinate_names:
        if n not in names:
            raise ModelError(f"{path}: no coordinate named '{n}'")
    coords = [cset.get(n) for n in coordinate_names]
    q = np.atleast_2d(np.asarray(q, dtype=float))
    lengths = np.empty((q.shape[0], len(muscles)))
    arms = np.empty((q.shape[0], len(muscles), len(coords)))
    for i, row in enumerate(q):
        set_pose(state, row)
        model.realizePosition(state)
        for j, m in enumerate(muscles):
            lengths[i, j] = m.getLength(state)
            for k, c in enumerate(coords):
                arms[i, j, k] = m.computeMomentArm(state, c)
    return lengths, arms


def muscle_lengths_fd(path, q, muscle_names, coordinate_names, step=1e-4, jump_tolerance=2e-3):
    """Muscle-tendon lengths (n, m) and moment arms (n, m, c) = -dL/dq by central finite
    differences of path lengths (step in rad or m), with coupled coordinates re-computed
    from their couplers at every perturbed pose. Where the forward and backward
    differences disagree by more than ``jump_tolerance`` (m per rad or m/m; a path-length
    discontinuity of OpenSim's wrapping between the two steps) the smaller one is used.

    Several times faster than ``computeMomentArm`` per muscle-coordinate pair when many
    muscles are evaluated; ``tests/test_surrogate.py`` checks it against
    ``computeMomentArm``.
    """
    model, state = load(path)
    names, set_pose = pose_setter(model)
    mus = model.getMuscles()
    muscles = []
    for n in muscle_names:
        if not mus.contains(n):
            raise ModelError(f"{path}: no muscle named '{n}'")
        muscles.append(mus.get(n))
    index = {n: i for i, n in enumerate(names)}
    cols = []
    for n in coordinate_names:
        if n not in index:
            raise ModelError(f"{path}: no coordinate named '{n}'")
        cols.append(index[n])
    dependents = [index[d] for d, _ind, _fn in enforced_couplers(model)]
    cset = model.getCoordinateSet()
    # OpenSim refuses (with a warning) to move a locked coordinate: use its default value
    locked = [(i, cset.get(i).getDefaultValue()) for i in range(cset.getSize())
              if cset.get(i).getDefaultLocked()]
    q = np.array(np.atleast_2d(np.asarray(q, dtype=float)))
    for i, value in locked:
        q[:, i] = value
    if q.shape[1] != len(names):
        raise DataError(f"poses need {len(names)} coordinate columns (OpenSim order), "
                        f"got {q.shape[1]}")

    def lengths_at(row):
        row = row.copy()
        row[dependents] = np.nan
        set_pose(state, row)
        model.realizePosition(state)
        return np.array([m.getLength(state) for m in muscles])

    n, m, c = q.shape[0], len(muscles), len(cols)
    lengths = np.empty((n, m))
    arms = np.empty((n, m, c))
    for i in range(n):
        lengths[i] = here = lengths_at(q[i])
        for k, col in enumerate(cols):
            plus, minus = q[i].copy(), q[i].copy()
            plus[col] += step
            minus[col] -= step
            forward = (lengths_at(plus) - here) / step
            backward = (here - lengths_at(minus)) / step
            slope = 0.5 * (forward + backward)
            # a step straddling a wrapping discontinuity of the path length makes one
            # one-sided difference huge: keep the other one there
            jump = np.abs(forward - backward) > jump_tolerance
            slope[jump] = np.where(np.abs(forward) < np.abs(backward), forward, backward)[jump]
            arms[i, :, k] = -slope
    return lengths, arms


def spanned_coordinates(path, muscle_names=None, samples=5, tol=1e-6, seed=0):
    """For each muscle, the coordinates it spans (non-zero moment arm at sampled poses)."""
    model, state = load(path)
    names, set_pose = pose_setter(model)
    info = model_info(path)["coordinates"]
    rng = np.random.default_rng(seed)
    lo = np.array([c["range"][0] for c in info])
    hi = np.array([c["range"][1] for c in info])
    free = [i for i, c in enumerate(info) if c["motion_type"] != "coupled" and not c["locked"]]
    poses = np.tile([c["default_value"] for c in info], (samples, 1))
    poses[:, free] = lo[free] + (hi[free] - lo[free]) * rng.uniform(0.2, 0.8, (samples, len(free)))
    for dep, _ind, _fn in enforced_couplers(model):
        poses[:, names.index(dep)] = np.nan
    mus = model.getMuscles()
    if muscle_names is None:
        muscle_names = [mus.get(i).getName() for i in range(mus.getSize())]
    candidates = [names[i] for i in free]
    _, arms = muscle_geometry(path, poses, muscle_names, candidates)
    spans = {}
    for j, m in enumerate(muscle_names):
        spans[m] = [c for k, c in enumerate(candidates) if np.max(np.abs(arms[:, j, k])) > tol]
    return spans


def version():
    return opensim.GetVersion() if hasattr(opensim, "GetVersion") else opensim.__version__
