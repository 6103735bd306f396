"""Joint model personalization (JMP): joint frames, marker positions and body scales fitted
to marker trials, as one nonlinear program with exact derivatives.

The unknowns are the chosen model parameters ``theta`` (changes of joint frame offsets
and orientations in the parent and child bodies, changes of marker locations in their
bodies, uniform body scale factors) *and* the pose ``q_f`` of every frame of every trial.
The problem is

.. math::

    \\min_{\\theta, q_1..q_F} \\; \\frac{1}{N} \\sum_f \\sum_m w_m
        \\lVert x_m(q_f, \\theta) - \\hat x_{m,f} \\rVert^2
        + \\lambda \\sum_i (\\theta_i / b_i)^2, \\quad |\\theta_i| \\le b_i

(marker distances in mm, N marker observations, ``b_i`` the bound of parameter i,
``lambda`` the change penalty in mm^2), solved by IPOPT with CasADi's exact first and
second derivatives through :class:`nmsm.dynamics.Skeleton`. Only the coordinates that move
the task's markers are unknowns; the others stay at their OpenSim IK values. The OpenSim
IK of the input model gives the initial poses, and OpenSim IK (``InverseKinematicsSolver``,
the solver of ``InverseKinematicsTool``) on the input and output models measures the
marker errors before and after. Units: SI and radians; marker errors are reported in mm.
"""
from __future__ import annotations

import os
import tempfile
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np
from scipy.spatial.transform import Rotation

from . import io, ipopt, opensim_bridge, results
from .dynamics import Skeleton
from .errors import DataError, ModelError, SettingsError
from .runtime import atomic_write, phase_logger, progress

_FIELDS = ("parent_translation", "parent_orientation", "child_translation", "child_orientation")
_AXES = "xyz"


# ----------------------------------------------------------------------------- task description
@dataclass
class JointFreedom:
    """Which frame components of one joint may change, and by how much (m, rad)."""
    joint: str
    parent_translation: tuple = (False, False, False)
    parent_orientation: tuple = (False, False, False)
    child_translation: tuple = (False, False, False)
    child_orientation: tuple = (False, False, False)
    translation_bounds: float = 0.05
    orientation_bounds: float = 0.5


@dataclass
class BodyFreedom:
    """Uniform scaling of a body and the axes (body frame) along which its markers may move."""
    body: str
    scale: bool = False
    move_markers: tuple = (False, False, False)
    scale_bounds: float = 0.2          # scale factor in [1 - b, 1 + b]
    marker_bounds: float = 0.05        # m


@dataclass
class MarkerTrial:
    """A marker trial: .trc file, time range (s, inclusive; None = all) and frame step."""
    marker_file: str
    time_range: tuple | None = None
    frame_step: int = 1
    name: str = ""

    def label(self) -> str:
        return self.name or Path(self.marker_file).stem


Trial = MarkerTrial  # old name


@dataclass
class Task:
    """One JMP task: trials, markers (with weights), and the free joints and bodies."""
    name: str
    trials: list
    markers: list
    joints: list = field(default_factory=list)
    bodies: list = field(default_factory=list)
    marker_weights: dict = field(default_factory=dict)   # marker -> weight (default 1)


def read_ik_marker_weights(path) -> dict:
    """Marker weights of an OpenSim IK setup file: {marker: weight} for tasks with apply=true."""
    path = Path(path)
    root = io.read_xml(path, "IK setup file", SettingsError)
    weights = {}
    for task in root.iter("IKMarkerTask"):
        apply = (task.findtext("apply") or "true").strip().lower() == "true"
        try:
            w = float(task.findtext("weight") or 1.0)
        except ValueError:
            raise SettingsError(f"{path}: marker task '{task.get('name')}' has a non-numeric "
                                "weight") from None
        if not np.isfinite(w):
            raise SettingsError(f"{path}: marker task '{task.get('name')}': weight {w} is not "
                                "a finite number")
        if apply and w > 0:
            weights[task.get("name")] = w
    if not weights:
        raise SettingsError(f"{path}: no IKMarkerTask with apply=true")
    return weights


def _bools(text, where):
    parts = (text or "").split()
    if len(parts) != 3 or any(p.lower() not in ("true", "false") for p in parts):
        raise SettingsError(f"{where}: expected three true/false values, got '{text}'")
    return tuple(p.lower() == "true" for p in parts)


def _reference_numbers(text, where, tag) -> list:
    """The numbers of a settings element's text; SettingsError naming it otherwise."""
    try:
        values = [float(x) for x in (text or "").split()]
    except ValueError:
        raise SettingsError(f"{where}: {tag}: '{(text or '').strip()}' is not a number") from None
    if not all(np.isfinite(values)):
        raise SettingsError(f"{where}: {tag}: '{(text or '').strip()}' is not a finite number")
    return values


def _reference_number(element, tag, default, where) -> float:
    values = _reference_numbers(element.findtext(tag), where, tag)
    if len(values) > 1:
        raise SettingsError(f"{where}: {tag}: one number expected, got {len(values)}")
    return values[0] if values else default


def tasks_from_reference_settings(path, marker_folder) -> list:
    """Tasks of a reference NMSM Pipeline JMP settings file (JMPTaskList), in index order.

    Marker file names are taken relative to ``marker_folder`` (only the file name is used).
    """
    path = Path(path)
    root = io.read_xml(path, "JMP settings file", SettingsError)
    tasks = []
    for t in root.iter("JMPTask"):
        name = t.get("name")
        where = f"{path}: task '{name}'"
        if (t.findtext("is_enabled") or "true").strip().lower() != "true":
            continue
        file_name = (t.findtext("marker_file_name") or "").replace("\\", "/").split("/")[-1]
        trc = Path(marker_folder) / file_name
        if not trc.is_file():
            raise SettingsError(f"{where}: marker file {trc} not found")
        tr = _reference_numbers(t.findtext("time_range"), where, "time_range")
        joints = []
        for j in t.iter("JMPJoint"):
            jw = f"{where}, joint '{j.get('name')}'"
            p, c = j.find("parent_frame_transformation"), j.find("child_frame_transformation")
            for tag, e in (("parent_frame_transformation", p), ("child_frame_transformation", c)):
                if e is None:
                    raise SettingsError(f"{jw}: no {tag}")
            joints.append(JointFreedom(
                j.get("name"),
                _bools(p.findtext("translation"), jw), _bools(p.findtext("orientation"), jw),
                _bools(c.findtext("translation"), jw), _bools(c.findtext("orientation"), jw),
                _reference_number(p, "translation_bounds", 0.05, jw),
                _reference_number(p, "orientation_bounds", 0.5, jw)))
        bodies = []
        for b in t.iter("JMPBody"):
            bodies.append(BodyFreedom(b.get("name"),
                                      (b.findtext("scale_body") or "false").strip() == "true",
                                      _bools(b.findtext("move_markers"), f"{where}, body")))
        index = _reference_number(t, "index", len(tasks) + 1, where)
        trial = MarkerTrial(str(trc), tuple(tr) if len(tr) == 2 else None)
        tasks.append((index, Task(name, [trial], (t.findtext("marker_names") or "").split(),
                                  joints, bodies)))
    return [t for _, t in sorted(tasks, key=lambda x: x[0])]


# ----------------------------------------------------------------------------- OpenSim IK
def inverse_kinematics_errors(model_path, trial: MarkerTrial, marker_weights: dict,
                              accuracy=1e-5):
    """OpenSim IK of a trial on a model: dict(time, marker_names, errors (n, m) in m, q, ...).

    Also adds ``rms`` (n,) per-frame marker RMS (m) and ``mean_rms`` (m). Results are
    remembered per (model file and its modification time, trial, weights, accuracy).
    """
    model_path, marker_file = Path(model_path).resolve(), Path(trial.marker_file).resolve()
    for p in (model_path, marker_file):
        if not p.is_file():
            raise DataError(f"{p}: file not found")
    key = (str(model_path), model_path.stat().st_mtime_ns, str(marker_file),
           marker_file.stat().st_mtime_ns, trial.time_range, int(trial.frame_step),
           tuple(sorted((str(m), float(w)) for m, w in marker_weights.items())), float(accuracy))
    if key not in _IK_CACHE:
        res = opensim_bridge.call("jmp.inverse_kinematics", str(model_path),
                                  str(marker_file), dict(marker_weights), trial.time_range,
                                  float(accuracy), int(trial.frame_step))
        res["rms"] = np.sqrt(np.mean(res["errors"] ** 2, axis=1))
        res["mean_rms"] = float(res["rms"].mean())
        if len(_IK_CACHE) > 32:
            _IK_CACHE.clear()
        _IK_CACHE[key] = res
    res = _IK_CACHE[key]
    return {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in res.items()}


_IK_CACHE: dict = {}


def _error_summary(res) -> dict:
    return dict(mean_rms_mm=1e3 * res["mean_rms"],
                max_rms_mm=1e3 * float(res["rms"].max()),
                frames=int(res["errors"].shape[0]),
                time=[float(t) for t in res["time"]],
                rms_mm=[1e3 * float(r) for r in res["rms"]],
                per_marker_mean_mm={m: 1e3 * float(res["errors"][:, k].mean())
                                    for k, m in enumerate(res["marker_names"])})


# ----------------------------------------------------------------------------- parameters
@dataclass
class Parameter:
    """One unknown: a joint frame component, a marker coordinate or a uniform body scale."""
    name: str                 # e.g. joint/knee_r/parent_orientation/x, body/pelvis/scale
    bound: float              # |change| <= bound (m, rad, or scale-factor change)
    unit: str


def _task_parameters(skeleton: Skeleton, task: Task) -> list:
    joints = {j.name: j for j in skeleton.joints}
    out = []
    for jf in task.joints:
        if jf.joint not in joints:
            raise ModelError(f"task '{task.name}': the model has no joint '{jf.joint}'")
        for f in _FIELDS:
            flags = getattr(jf, f)
            if len(flags) != 3:
                raise SettingsError(f"task '{task.name}', joint '{jf.joint}': {f} needs 3 flags")
            for k, free in enumerate(flags):
                if free:
                    trans = f.endswith("translation")
                    out.append(Parameter(f"joint/{jf.joint}/{f}/{_AXES[k]}",
                                         float(jf.translation_bounds if trans else
                                               jf.orientation_bounds), "m" if trans else "rad"))
    markers = {m.name: m for m in skeleton.markers}
    unknown = [m for m in task.markers if m not in markers]
    if unknown:
        raise ModelError(f"task '{task.name}': the model has no markers {unknown}")
    for bf in task.bodies:
        if bf.body not in skeleton.body_names:
            raise ModelError(f"task '{task.name}': the model has no body '{bf.body}'")
        if bf.scale:
            out.append(Parameter(f"body/{bf.body}/scale", float(bf.scale_bounds), "1"))
        for name in task.markers:
            if markers[name].body != bf.body:
                continue
            for k, free in enumerate(bf.move_markers):
                if free:
                    out.append(Parameter(f"marker/{name}/location/{_AXES[k]}",
                                         float(bf.marker_bounds), "m"))
    return out


def _parameter_expressions(skeleton: Skeleton, parameters, theta, markers):
    """Skeleton parameter names and their values as functions of the changes ``theta``.

    A uniform body scale factor ``s = 1 + theta`` multiplies the three scale factors of the
    body, so every joint frame offset on the body and its mass centre scale; its markers do
    not (they stay where they were placed on the skin): a marker on a scaled body enters
    with location ``(r0 + change) / s``, which the skeleton multiplies back by ``s``.
    """
    names, values = [], []
    scales = {}
    for k, p in enumerate(parameters):
        if p.name.startswith("body/"):
            scales[p.name.split("/")[1]] = 1 + theta[k]
            for a in _AXES:
                names.append(f"{p.name}/{a}")
                values.append(1 + theta[k])
    body_of = {m.name: m.body for m in skeleton.markers}
    changes = {p.name: theta[k] for k, p in enumerate(parameters) if not p.name.startswith("body/")}
    for n in changes:
        if n.startswith("joint/"):
            names.append(n)
            values.append(float(skeleton.parameter_values([n])[0]) + changes[n])
    for m in markers:
        for a in _AXES:
            n = f"marker/{m}/location/{a}"
            if n in changes or body_of[m] in scales:
                value = float(skeleton.parameter_values([n])[0]) + changes.get(n, 0.0)
                names.append(n)
                values.append(value / scales[body_of[m]] if body_of[m] in scales else value)
    return names, values


def _driving_coordinates(skeleton: Skeleton, markers) -> list:
    """Indices of the independent, unlocked coordinates that move the given markers."""
    by_child = {j.child_body: j for j in skeleton.joints}
    body_of = {m.name: m.body for m in skeleton.markers}
    joints = set()
    for m in markers:
        body = body_of[m]
        while body in by_child:
            joints.add(by_child[body].name)
            body = by_child[body].parent_body
    dependent = {c.dependent for c in skeleton.couplers}
    return [i for i, c in enumerate(skeleton.coordinates)
            if c.joint in joints and c.name not in dependent and not c.locked]


# ----------------------------------------------------------------------------- the NLP
@dataclass
class _TrialData:
    task: str
    trial: MarkerTrial
    markers: list
    weights: np.ndarray       # (m,)
    target: np.ndarray        # (n, m, 3) m, NaN -> 0 with mask 0
    mask: np.ndarray          # (n, m)
    q0: np.ndarray            # (n, n_coords) OpenSim IK on the input model


def _trial_targets(trial: MarkerTrial, markers, ik):
    from .io import read_trc

    df = read_trc(trial.marker_file, gaps="keep")
    times = df.index.to_numpy()
    rows = [int(np.argmin(np.abs(times - t))) for t in ik["time"]]
    if np.max(np.abs(times[rows] - ik["time"])) > 1e-6:
        raise DataError(f"{trial.marker_file}: frame times differ from OpenSim's reading")
    missing = [m for m in markers if (m, "x") not in df.columns]
    if missing:
        raise DataError(f"{trial.marker_file}: markers {missing} are not in the file")
    target = np.stack([df[m].to_numpy()[rows][:, :3] for m in markers], axis=1)
    mask = np.isfinite(target).all(axis=2).astype(float)
    return np.nan_to_num(target), mask


def solve_personalization(skeleton: Skeleton, parameters: list, trials: list,
                          change_penalty=1.0, tolerance=1e-8, max_iterations=500,
                          logger=None) -> dict:
    """Solve the JMP nonlinear program (see the module docstring).

    ``parameters``: list of :class:`Parameter`; ``trials``: list of ``_TrialData`` (poses
    ``q0`` are the initial guess). Returns dict(theta (changes), q per trial, cost_mm2,
    initial_cost_mm2, iterations, status, wall_time_s, n_variables).
    """
    n_theta = len(parameters)
    theta = ca.MX.sym("theta", n_theta)
    all_markers = list(dict.fromkeys(m for td in trials for m in td.markers))
    names, exprs = _parameter_expressions(skeleton, parameters, theta, all_markers)
    pvec = ca.vertcat(*exprs)
    couple = skeleton.casadi_couplers()
    variables, lower, upper, guess = [theta], [-np.array([p.bound for p in parameters])], \
        [np.array([p.bound for p in parameters])], [np.zeros(n_theta)]
    cost = 0
    n_obs = sum(float(t.mask.sum()) for t in trials)
    if n_obs == 0:
        raise DataError("no marker observation in the JMP trials")
    pose_slices = []
    offset = n_theta
    for td in trials:
        free = _driving_coordinates(skeleton, td.markers)
        n, nc = td.q0.shape[0], skeleton.n_coordinates
        fn = skeleton.casadi_marker_positions(tuple(names), td.markers)
        qf = ca.SX.sym("qf", len(free))
        qfix = ca.SX.sym("qfix", nc)
        ps = ca.SX.sym("p", len(names))
        tgt = ca.SX.sym("target", len(td.markers), 3)
        wm = ca.SX.sym("w", len(td.markers))
        full = [qfix[i] for i in range(nc)]
        for k, i in enumerate(free):
            full[i] = qf[k]
        q_full = couple(ca.vertcat(*full))
        d = (fn(q_full, ps) - tgt) * 1e3           # mm
        frame_cost = ca.sum1(wm * ca.sum2(d ** 2))
        frame_fn = ca.Function("frame_cost", [qf, qfix, ps, tgt, wm], [frame_cost])
        mapped = frame_fn.map(n, "thread", 2)
        Q = ca.MX.sym(f"q_{td.trial.label()}", len(free), n)
        weights = (td.weights[None, :] * td.mask).T          # (m, n)
        # mapped inputs stack horizontally: target (m x 3) blocks per frame
        targets = np.hstack([td.target[f] for f in range(n)])
        cost = cost + ca.sum2(mapped(Q, ca.DM(td.q0.T), ca.repmat(pvec, 1, n),
                                     ca.DM(targets), ca.DM(weights)))
        variables.append(ca.vec(Q))
        lower.append(np.full(len(free) * n, -np.inf))
        upper.append(np.full(len(free) * n, np.inf))
        guess.append(td.q0[:, free].T.ravel(order="F"))
        pose_slices.append((offset, free, n))
        offset += len(free) * n
    bounds = np.array([p.bound for p in parameters])
    penalty = float(change_penalty) * ca.sumsqr(theta / ca.DM(bounds)) if n_theta else 0
    objective = cost / n_obs + penalty
    x = ca.vertcat(*variables)
    solver = ipopt.nlp_solver("jmp", {"x": x, "f": objective}, tolerance=float(tolerance),
                              max_iterations=int(max_iterations))
    x0 = np.concatenate(guess)
    f_initial = float(ca.Function("f", [x], [cost / n_obs])(x0))
    sol = ipopt.check(ipopt.solve(solver, x0=x0, lbx=np.concatenate(lower),
                                  ubx=np.concatenate(upper)), "JMP")
    wall = sol.seconds
    xs = sol.x
    q_out = []
    for (start, free, n), td in zip(pose_slices, trials):
        q = td.q0.copy()
        q[:, free] = xs[start:start + len(free) * n].reshape(n, len(free))
        q_out.append(q)
    result = dict(theta=xs[:n_theta], q=q_out,
                  cost_mm2=float(ca.Function("f", [x], [cost / n_obs])(xs)),
                  initial_cost_mm2=f_initial, iterations=sol.iterations,
                  status=sol.status, wall_time_s=wall, n_variables=int(x.numel()))
    if logger is not None:
        logger.info("IPOPT: %s after %d iterations, %.1f s, %d unknowns; mean squared marker "
                    "distance %.2f -> %.2f mm^2", result["status"], result["iterations"], wall,
                    result["n_variables"], f_initial, result["cost_mm2"])
    return result


def synthesize_trial(model_path, q, time, markers, trc_path, noise=0.0, seed=0) -> Path:
    """Write a .trc of the model's markers (OpenSim positions) at poses ``q`` (n, n_coords).

    ``noise``: standard deviation (m) of Gaussian noise added to every coordinate.
    """
    import pandas as pd

    from .io import write_trc

    q = np.atleast_2d(np.asarray(q, float))
    pos = opensim_bridge.call("marker_positions", str(model_path), q, list(markers))
    pos = pos + np.random.default_rng(seed).normal(0.0, float(noise), pos.shape)
    columns = pd.MultiIndex.from_product([list(markers), list(_AXES)])
    df = pd.DataFrame(pos.reshape(len(q), -1), index=pd.Index(np.asarray(time, float),
                                                             name="time"), columns=columns)
    rate = 1.0 / float(np.median(np.diff(time))) if len(time) > 1 else 100.0
    return write_trc(trc_path, df, units="m", rate=rate)


def _rotation_xyz(angles):
    """Body-fixed X-Y-Z rotation matrix (OpenSim's frame orientation) of three angles (rad)."""
    return Rotation.from_euler("XYZ", np.asarray(angles, float)).as_matrix()


def joint_axis(skeleton: Skeleton, joint: str, index: int = 0):
    """Rotation axis ``index`` of a joint (CustomJoint: its index-th rotation axis, 0 is
    e.g. knee flexion; PinJoint: the z axis of its parent frame) in the parent body.

    Returns (origin of the parent offset frame in the parent body (m), unit axis).
    """
    joints = {j.name: j for j in skeleton.joints}
    if joint not in joints:
        raise ModelError(f"{skeleton.path}: no joint named '{joint}'")
    j = joints[joint]
    if j.type == "CustomJoint":
        axis = np.asarray(j.spatial_transform[index]["axis"], float)
    elif j.type == "PinJoint":
        axis = np.array([0.0, 0.0, 1.0])
    else:
        raise ModelError(f"{skeleton.path}: joint '{joint}' is a {j.type}; axes are defined "
                         "here for CustomJoint and PinJoint")
    return np.asarray(j.parent_translation, float), \
        _rotation_xyz(j.parent_orientation) @ (axis / np.linalg.norm(axis))


# ----------------------------------------------------------------------------- model output
def _final_geometry(skeleton: Skeleton, parameters, theta):
    """Scale factors, joint frames and marker locations to write (final values, m/rad).

    Joint frame translations on a scaled body are multiplied by its scale factor; markers
    keep their (changed) locations, including every marker of a scaled body (OpenSim's
    Model.scale moves them, so they are written back).
    """
    scales = {}
    for p, t in zip(parameters, theta):
        if p.name.startswith("body/"):
            scales[p.name.split("/")[1]] = 1.0 + float(t)
    changes = {p.name: float(t) for p, t in zip(parameters, theta)}
    joint_frames, marker_locations = {}, {}
    for j in skeleton.joints:
        touched = any(n.startswith(f"joint/{j.name}/") for n in changes)
        if not (touched or j.parent_body in scales or j.child_body in scales):
            continue
        fields = {}
        for f in _FIELDS:
            body = j.parent_body if f.startswith("parent") else j.child_body
            value = np.array(getattr(j, f), float) + \
                np.array([changes.get(f"joint/{j.name}/{f}/{a}", 0.0) for a in _AXES])
            if f.endswith("translation"):
                value = value * scales.get(body, 1.0)
            fields[f] = value.tolist()
        joint_frames[j.name] = fields
    for m in skeleton.markers:
        delta = np.array([changes.get(f"marker/{m.name}/location/{a}", 0.0) for a in _AXES])
        if m.body in scales or np.any(delta != 0):
            marker_locations[m.name] = (np.array(m.location, float) + delta).tolist()
    return {b: [s, s, s] for b, s in scales.items()}, joint_frames, marker_locations


def write_model(input_model, output_model, skeleton, parameters, theta, name=None) -> Path:
    """Write the personalized .osim (OpenSim reloads it as a check); returns its path."""
    scales, frames, markers = _final_geometry(skeleton, parameters, theta)
    out = opensim_bridge.call("jmp.write_personalized_model", str(input_model),
                              str(output_model), frames, markers, scales, name)
    return Path(out["path"])


# ----------------------------------------------------------------------------- the phase
@dataclass
class JMPResult:
    """Result of :func:`personalize`: output model, parameter changes, marker errors."""
    input_model: str
    output_model: str
    mode: str
    parameters: list              # dicts: name, task, initial, final, change, bound, unit
    errors_before: dict           # trial -> summary (mean_rms_mm, per_marker_mean_mm, ...)
    errors_after: dict
    solver: list                  # per solved problem: status, iterations, wall time ...
    tasks: list = field(default_factory=list)

    def table(self):
        """pandas DataFrame: mean per-frame marker RMS (mm) before/after per trial."""
        import pandas as pd

        rows = [dict(trial=k, before_mm=self.errors_before[k]["mean_rms_mm"],
                     after_mm=self.errors_after.get(k, {}).get("mean_rms_mm", np.nan))
                for k in self.errors_before]
        return pd.DataFrame(rows).set_index("trial")

    def save(self, folder) -> Path:
        """Write the personalized model (copied atomically when it lies elsewhere) and
        ``result.json`` into ``folder``; returns the path of ``result.json``."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        out = Path(self.output_model)
        target = folder / out.name
        if out.resolve() != target.resolve():
            with atomic_write(target, "wb") as fh:
                fh.write(out.read_bytes())
        data = asdict(self)
        data["output_model"] = target.name
        return results.write_metadata(folder, "jmp", data) / results.METADATA_FILE

    @classmethod
    def load(cls, folder) -> "JMPResult":
        """The result saved in ``folder`` (``result.json`` or the older
        ``personalization.json``); DataError naming the folder or file otherwise."""
        folder = Path(folder)
        data = results.read_metadata(folder, "jmp", "JMP result")
        for key in ("phase", "version", "nmsm"):
            data.pop(key, None)
        results.require_file(folder, data["output_model"], "JMP result")
        data["output_model"] = str(folder / data["output_model"])
        return cls(**data)


def load(folder) -> JMPResult:
    """Read a saved :class:`JMPResult`."""
    return JMPResult.load(folder)


def _prepare_trials(model_path, tasks, accuracy, logger):
    data = []
    skeleton = Skeleton.from_osim(model_path)
    for task in tasks:
        for m in task.markers:
            if m not in skeleton.marker_names:
                raise ModelError(f"task '{task.name}': the model has no marker '{m}'")
        if not task.markers:
            raise SettingsError(f"task '{task.name}': no markers")
        weights = {m: float(task.marker_weights.get(m, 1.0)) for m in task.markers}
        for trial in task.trials:
            ik = inverse_kinematics_errors(model_path, trial, weights, accuracy)
            target, mask = _trial_targets(trial, task.markers, ik)
            q0 = np.array(ik["q"])
            if ik["coordinate_names"] != skeleton.coordinate_names:
                raise ModelError(f"{model_path}: coordinate order differs between OpenSim and "
                                 "nmsm.dynamics")
            data.append(_TrialData(task.name, trial, list(task.markers),
                                   np.array([weights[m] for m in task.markers]), target, mask, q0))
            if logger:
                logger.info("task '%s', trial %s: %d frames, %d markers; OpenSim IK marker RMS "
                            "%.2f mm on the start model", task.name, trial.label(), len(q0),
                            len(task.markers), 1e3 * ik["mean_rms"])
    return data


def personalize(input_model, tasks, results_dir=None, mode="sequential",
                evaluation=None, change_penalty=1.0, accuracy=1e-5, tolerance=1e-8,
                max_iterations=500, output_name=None, *, results_directory=None) -> JMPResult:
    """Run JMP tasks on ``input_model`` (.osim) and write the personalized model.

    ``mode``: ``"sequential"`` (tasks in order, each starting from the previous task's
    model) or ``"simultaneous"`` (one problem with every task's trials and parameters; a
    parameter freed by two tasks takes the larger bound). ``evaluation``: list of
    ``(MarkerTrial, marker_weights)``: OpenSim IK on the input and output models gives the
    per-trial, per-marker errors (default: each task trial with its task markers).
    Writes ``<results_dir>/<output_name>`` and ``result.json`` (``results_dir`` None: a
    new temporary folder). ``results_directory``: the old name of ``results_dir``
    (deprecated).
    """
    if results_directory is not None:
        if results_dir is not None:
            raise SettingsError("give results_dir only (results_directory is its old name)")
        warnings.warn("jmp.personalize: results_directory is deprecated; use results_dir",
                      DeprecationWarning, stacklevel=2)
        results_dir = results_directory
    input_model = Path(input_model).resolve()
    if mode not in ("sequential", "simultaneous"):
        raise SettingsError(f"JMP mode must be 'sequential' or 'simultaneous', got '{mode}'")
    if not tasks:
        raise SettingsError("JMP needs at least one task")
    if results_dir is None:
        results_dir = tempfile.mkdtemp(prefix="nmsm_jmp_")
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    logger = phase_logger("jmp", results_dir)
    output_name = output_name or f"{input_model.stem}_jmp.osim"
    output_model = results_dir / output_name
    logger.info("JMP of %s, %d task(s), %s", input_model, len(tasks), mode)
    groups = [tasks] if mode == "simultaneous" else [[t] for t in tasks]
    current = input_model
    records, solver_stats = [], []
    for k, group in enumerate(progress(groups, desc="JMP tasks")):
        skeleton = Skeleton.from_osim(current)
        params = {}
        owner = {}
        for task in group:
            for p in _task_parameters(skeleton, task):
                if p.name in params:
                    params[p.name].bound = max(params[p.name].bound, p.bound)
                else:
                    params[p.name], owner[p.name] = p, task.name
        parameters = list(params.values())
        if not parameters:
            raise SettingsError(f"task(s) {[t.name for t in group]} free no parameter")
        trials = _prepare_trials(current, group, accuracy, logger)
        sol = solve_personalization(skeleton, parameters, trials, change_penalty, tolerance,
                                    max_iterations, logger)
        last = k == len(groups) - 1
        target = output_model if last else results_dir / f"_task{k + 1}.osim"
        write_model(current, target, skeleton, parameters, sol["theta"],
                    name=Path(output_name).stem)
        for p, t in zip(parameters, sol["theta"]):
            start = 1.0 if p.name.startswith("body/") else \
                float(skeleton.parameter_values([p.name])[0])
            records.append(dict(name=p.name, task=owner[p.name], initial=start,
                                final=start + float(t), change=float(t), bound=p.bound,
                                unit=p.unit))
        solver_stats.append({k2: v for k2, v in sol.items() if k2 not in ("theta", "q")} |
                            dict(tasks=[t.name for t in group]))
        if current != input_model:
            os.remove(current)
        current = target
    if evaluation is None:
        evaluation = [(trial, {m: t.marker_weights.get(m, 1.0) for m in t.markers})
                      for t in tasks for trial in t.trials]
    before, after = evaluate(input_model, output_model, evaluation, accuracy, logger)
    result = JMPResult(str(input_model), str(output_model), mode, records, before, after,
                       solver_stats, [asdict(t) for t in tasks])
    result.save(results_dir)
    return result


def evaluate(input_model, output_model, evaluation, accuracy=1e-5, logger=None):
    """OpenSim IK marker errors of each evaluation trial on both models: (before, after)."""
    before, after = {}, {}
    for trial, weights in evaluation:
        key = trial.label()
        b = inverse_kinematics_errors(input_model, trial, weights, accuracy)
        a = inverse_kinematics_errors(output_model, trial, weights, accuracy)
        before[key], after[key] = _error_summary(b), _error_summary(a)
        if logger:
            logger.info("trial %s: mean per-frame marker RMS (OpenSim IK) %.2f -> %.2f mm",
                        key, before[key]["mean_rms_mm"], after[key]["mean_rms_mm"])
    return before, after


# ----------------------------------------------------------------------------- settings / CLI
SETTINGS_TEMPLATE = """\
# Joint model personalization: nmsm jmp settings.toml
# Paths are relative to this file. Units: m, rad; marker errors are reported in mm.
input_model = ""                      # scaled .osim
results_dir = "jmp"                   # output .osim, result.json, log.txt
output_model = ""                     # file name of the personalized model ("" = <input>_jmp.osim)
mode = "sequential"                   # "sequential" (tasks in order) or "simultaneous" (one problem)
change_penalty = 1.0                  # mm^2 added when a parameter moves by its full bound
ik_accuracy = 1e-5                    # OpenSim IK accuracy (initial poses and evaluation)
tolerance = 1e-8                      # IPOPT convergence tolerance
max_iterations = 500                  # IPOPT iteration limit

# One [[tasks]] table per task:
# [[tasks]]
# name = "Right Knee"
# markers = ["R_Thigh_Lateral", "R_Thigh_Superior", "R_Shank_Superior"]
# ik_settings = ""                    # optional OpenSim IK setup: its marker weights apply
# [[tasks.trials]]
# marker_file = "markers/RightKnee_markers.trc"
# time_range = [0.0, 1.64]            # s; [] = whole file
# frame_step = 1                      # use every n-th frame
# [tasks.joints.knee_r]
# parent_translation = [false, false, false]
# parent_orientation = [true, true, false]
# child_translation = [false, false, false]
# child_orientation = [true, true, false]
# translation_bounds = 0.05           # m
# orientation_bounds = 0.5            # rad
# [tasks.bodies.pelvis]
# scale = true                        # one uniform scale factor
# move_markers = [false, false, false]
# scale_bounds = 0.2
# marker_bounds = 0.05                # m
tasks = []

# Trials evaluated with OpenSim IK on the input and output model ([] = the task trials):
# [[evaluation]]
# marker_file = "markers/RightKnee_markers.trc"
# ik_settings = "settings/IKSettingsRightKnee.xml"   # marker weights (apply=true)
# time_range = []
# frame_step = 1
evaluation = []
"""

_TRIAL_KEYS = {"marker_file": str, "time_range": list, "frame_step": int, "name": str}
_JOINT_KEYS = {f: list for f in _FIELDS} | {"translation_bounds": (int, float),
                                              "orientation_bounds": (int, float)}
_BODY_KEYS = {"scale": bool, "move_markers": list, "scale_bounds": (int, float),
              "marker_bounds": (int, float)}


def _check_keys(table, allowed, where):
    if not isinstance(table, dict):
        raise SettingsError(f"{where} must be a table")
    for key, value in table.items():
        if key not in allowed:
            raise SettingsError(f"{where}: unknown key '{key}' (known: {', '.join(allowed)})")
        kind = allowed[key]
        if kind is not None and (not isinstance(value, kind) or
                                 (kind in (int, (int, float)) and isinstance(value, bool))):
            raise SettingsError(f"{where}: '{key}' has the wrong type ({value!r})")


def _trial_from(table, settings, where):
    from .settings import resolve_path

    _check_keys(table, _TRIAL_KEYS | {"ik_settings": str}, where)
    if "marker_file" not in table:
        raise SettingsError(f"{where}: marker_file is missing")
    path = resolve_path({"_settings_path": settings["_settings_path"],
                         "marker_file": table["marker_file"]}, "marker_file")
    tr = table.get("time_range", [])
    if tr and (len(tr) != 2 or tr[1] < tr[0]):
        raise SettingsError(f"{where}: time_range must be [start, end] in s, got {tr}")
    return MarkerTrial(str(path), tuple(float(x) for x in tr) if tr else None,
                 int(table.get("frame_step", 1)), table.get("name", ""))


def tasks_from_settings(settings) -> list:
    """Task objects from a loaded settings dict (see SETTINGS_TEMPLATE)."""
    from .settings import resolve_path

    src = settings.get("_settings_path", "settings")
    tasks = []
    for i, t in enumerate(settings["tasks"]):
        where = f"{src}: tasks[{i}]"
        _check_keys(t, {"name": str, "markers": list, "ik_settings": str, "trials": list,
                        "joints": dict, "bodies": dict}, where)
        name = t.get("name", f"task {i + 1}")
        trials = [_trial_from(tr, settings, f"{where}.trials[{k}]")
                  for k, tr in enumerate(t.get("trials", []))]
        if not trials:
            raise SettingsError(f"{where}: no [[tasks.trials]]")
        weights = {}
        if t.get("ik_settings"):
            weights = read_ik_marker_weights(resolve_path(
                {"_settings_path": src, "p": t["ik_settings"]}, "p"))
        joints = []
        for jname, jt in t.get("joints", {}).items():
            _check_keys(jt, _JOINT_KEYS, f"{where}.joints.{jname}")
            kw = {f: tuple(bool(x) for x in jt.get(f, [False] * 3)) for f in _FIELDS}
            joints.append(JointFreedom(jname, **kw,
                                       translation_bounds=float(jt.get("translation_bounds", 0.05)),
                                       orientation_bounds=float(jt.get("orientation_bounds", 0.5))))
        bodies = []
        for bname, bt in t.get("bodies", {}).items():
            _check_keys(bt, _BODY_KEYS, f"{where}.bodies.{bname}")
            bodies.append(BodyFreedom(bname, bool(bt.get("scale", False)),
                                      tuple(bool(x) for x in bt.get("move_markers", [False] * 3)),
                                      float(bt.get("scale_bounds", 0.2)),
                                      float(bt.get("marker_bounds", 0.05))))
        tasks.append(Task(name, trials, list(t.get("markers", [])), joints, bodies,
                          {m: weights.get(m, 1.0) for m in t.get("markers", [])}))
    if not tasks:
        raise SettingsError(f"{src}: no [[tasks]]")
    return tasks


def run_settings(settings: dict, settings_path) -> JMPResult:
    """Run JMP from a settings file (``nmsm jmp settings.toml``)."""
    from .settings import resolve_path

    src = settings.get("_settings_path", str(settings_path))
    settings = dict(settings, _settings_path=src)
    model = resolve_path(settings, "input_model")
    results = resolve_path(settings, "results_dir", must_exist=False)
    tasks = tasks_from_settings(settings)
    evaluation = None
    if settings["evaluation"]:
        evaluation = []
        for i, e in enumerate(settings["evaluation"]):
            where = f"{src}: evaluation[{i}]"
            trial = _trial_from(e, settings, where)
            if not e.get("ik_settings"):
                raise SettingsError(f"{where}: ik_settings is needed for the marker weights")
            evaluation.append((trial, read_ik_marker_weights(resolve_path(
                {"_settings_path": src, "p": e["ik_settings"]}, "p"))))
    result = personalize(model, tasks, results, settings["mode"], evaluation,
                         settings["change_penalty"], settings["ik_accuracy"],
                         settings["tolerance"], settings["max_iterations"],
                         settings["output_model"] or None)
    print(result.table().round(2).to_string())
    return result
