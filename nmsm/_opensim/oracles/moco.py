"""OpenSim Moco on nmsm's problems, for side-by-side benchmarks (bench/moco.py).

Runs only in the OpenSim worker (see :mod:`nmsm._opensim`); imports opensim, never casadi.

- :func:`track`: torque-driven state tracking of one gait cycle (a ``MocoStudy`` with a
  ``MocoStateTrackingGoal`` and a ``MocoControlGoal``; Hermite-Simpson, Moco's defaults for
  derivatives), measured ground reactions as external loads, one ``CoordinateActuator``
  per free coordinate (the pelvis ones are the residual actuators).
- :func:`inverse`: ``MocoInverse`` of a muscle-driven model with prescribed kinematics and
  external loads (minimum squared excitations, DeGrooteFregly muscles, rigid tendons).

Both prepare the model the way Moco needs it (:func:`write_model`, also a task so that
tests can check it against OpenSim's inverse dynamics of the original model): Moco accepts
no locked coordinates, so a joint whose coordinates are all locked becomes a WeldJoint *at
its locked pose*, and a locked coordinate of a joint that keeps a free one (knee adduction)
becomes a constant rotation of that joint. The patellae either follow their couplers
(``keep_couplers``, needed where muscles wrap over them) or are welded at the default pose
(torque-driven tracking: 0.08 kg each). Moco's console output goes to a log file
(``log_path``). Results are plain data (numpy arrays, numbers, names).
"""
from __future__ import annotations

import contextlib
import os
import shlex
import subprocess
import tempfile
import time
import xml.etree.ElementTree as ET

import numpy as np
import opensim

from ...console import console_to, ipopt_iterations
from ...errors import DataError, OpenSimError
from ..core import load

opensim.Logger.removeFileSink()
opensim.Logger.setLevelString("Warn")


def _weld_frames(model_path, joint_names):
    """(translation, body-fixed XYZ orientation) of each joint's child body in its parent
    body at the model's default pose (locked coordinates at their locked values): the
    parent offset frame of the WeldJoint that replaces it, with an identity child offset."""
    model, state = load(model_path)
    out = {}
    for name in joint_names:
        joint = model.getJointSet().get(name)
        parent_body = joint.getParentFrame().findBaseFrame()
        # findTransformBetween: this frame (the child body) expressed in the other one
        X = joint.getChildFrame().findBaseFrame().findTransformBetween(state, parent_body)
        p, r = X.p(), X.R().convertRotationToBodyFixedXYZ()
        out[name] = ([p.get(k) for k in range(3)], [r.get(k) for k in range(3)])
    return out


def write_model(model_path, folder, keep_forces=None, keep_couplers=False):
    """Write a copy of ``model_path`` that Moco accepts into ``folder``; returns its path.

    ``keep_forces``: names of ForceSet entries to keep (default: none, torque-driven use);
    ``keep_couplers``: keep the CoordinateCouplerConstraints and their joints (muscles
    attached to a patella need it) instead of welding the coupled joints.
    """
    tree = ET.parse(model_path)
    root = tree.getroot()
    jointset = root.find(".//JointSet/objects")
    couplers = root.find(".//ConstraintSet/objects")
    dependent = set()
    if couplers is not None and not keep_couplers:
        for c in list(couplers):
            if c.tag == "CoordinateCouplerConstraint":
                dependent.add(c.findtext("dependent_coordinate_name").strip())
                couplers.remove(c)
    weld, constants = [], {}
    for joint in jointset:
        coords = joint.find("coordinates")
        if coords is None or len(coords) == 0:
            continue
        fixed = [c for c in coords if c.findtext("locked", "false").strip() == "true"
                 or c.get("name") in dependent]
        if len(fixed) == len(coords):
            weld.append(joint.get("name"))
        elif fixed:
            if joint.tag != "CustomJoint":
                raise OpenSimError(f"{model_path}: joint {joint.get('name')} mixes locked and "
                                   "free coordinates and is not a CustomJoint")
            constants[joint.get("name")] = {c.get("name"): float(c.findtext("default_value"))
                                            for c in fixed}
    frames = _weld_frames(model_path, weld)
    for k, joint in enumerate(list(jointset)):
        name = joint.get("name")
        if name in constants:
            free = next(c.get("name") for c in joint.find("coordinates")
                        if c.get("name") not in constants[name])
            for axis in joint.find("SpatialTransform"):
                names = (axis.findtext("coordinates") or "").split()
                hit = [n for n in names if n in constants[name]]
                if not hit:
                    continue
                fn = axis.find("LinearFunction")
                if len(names) != 1 or fn is None:
                    raise OpenSimError(f"{model_path}: joint {name}, axis {axis.get('name')}: "
                                       "only a linear function of one locked coordinate can "
                                       "be made constant")
                slope, offset = (float(v) for v in fn.findtext("coefficients").split())
                axis.find("coordinates").text = free
                fn.find("coefficients").text = f"0 {slope * constants[name][hit[0]] + offset!r}"
            coords = joint.find("coordinates")
            for c in list(coords):
                if c.get("name") in constants[name]:
                    coords.remove(c)
        elif name in weld:
            new = ET.Element("WeldJoint", name=name)
            for tag in ("socket_parent_frame", "socket_child_frame", "frames"):
                new.append(joint.find(tag))
            parent = new.findtext("socket_parent_frame").strip()
            child = new.findtext("socket_child_frame").strip()
            offsets = {f.get("name"): f for f in new.find("frames")}
            if parent not in offsets or child not in offsets:
                raise OpenSimError(f"{model_path}: joint {name} has no offset frames")
            p, r = frames[name]
            offsets[parent].find("translation").text = " ".join(repr(v) for v in p)
            offsets[parent].find("orientation").text = " ".join(repr(v) for v in r)
            for tag, value in (("translation", "0 0 0"), ("orientation", "0 0 0")):
                offsets[child].find(tag).text = value
            jointset.remove(joint)
            jointset.insert(k, new)
    forces = root.find(".//ForceSet/objects")
    keep = set(keep_forces or ())
    for f in list(forces):
        if f.get("name") not in keep:
            forces.remove(f)
    geometry = os.path.join(os.path.dirname(os.path.abspath(model_path)), "Geometry")
    path = os.path.join(folder, "moco_" + os.path.basename(model_path))
    tree.write(path)
    if os.path.isdir(geometry) and not os.path.exists(os.path.join(folder, "Geometry")):
        os.symlink(geometry, os.path.join(folder, "Geometry"))
    return path


def _write_loads(folder, time_s, load_bodies, loads):
    """Storage file + ExternalLoads .xml for per-body (force, point, torque) in ground."""
    loads = np.asarray(loads, float)
    if loads.shape != (len(time_s), 9 * len(load_bodies)):
        raise DataError(f"loads have shape {loads.shape}, expected "
                        f"({len(time_s)}, {9 * len(load_bodies)})")
    labels = []
    for body in load_bodies:
        labels += [f"{body}_force_v{c}" for c in "xyz"] + [f"{body}_force_p{c}" for c in "xyz"]
        labels += [f"{body}_torque_{c}" for c in "xyz"]
    sto = os.path.join(folder, "ground_reactions.sto")
    with open(sto, "w") as f:
        f.write(f"ground_reactions\nversion=1\nnRows={len(time_s)}\nnColumns={len(labels) + 1}\n"
                "inDegrees=no\nendheader\n" + "\t".join(["time"] + labels) + "\n")
        for t, row in zip(time_s, loads):
            f.write("\t".join(repr(float(v)) for v in (t, *row)) + "\n")
    forces = "".join(
        f"<ExternalForce name=\"{body}_load\"><applied_to_body>{body}</applied_to_body>"
        "<force_expressed_in_body>ground</force_expressed_in_body>"
        "<point_expressed_in_body>ground</point_expressed_in_body>"
        f"<force_identifier>{body}_force_v</force_identifier>"
        f"<point_identifier>{body}_force_p</point_identifier>"
        f"<torque_identifier>{body}_torque_</torque_identifier>"
        "<data_source_name>ground_reactions</data_source_name></ExternalForce>"
        for body in load_bodies)
    xml = os.path.join(folder, "external_loads.xml")
    with open(xml, "w") as f:
        f.write("<?xml version=\"1.0\" encoding=\"UTF-8\" ?><OpenSimDocument Version=\"40500\">"
                f"<ExternalLoads name=\"ground_reactions\"><objects>{forces}</objects><groups/>"
                f"<datafile>{sto}</datafile></ExternalLoads></OpenSimDocument>")
    return xml


def _table(time_s, labels, values):
    table = opensim.TimeSeriesTable()
    table.setColumnLabels(list(labels))
    table.addTableMetaDataString("inDegrees", "no")
    for t, row in zip(time_s, np.asarray(values, float)):
        table.appendRow(float(t), opensim.RowVector([float(v) for v in row]))
    return table


def _coordinate_paths(model, names):
    cset = model.getCoordinateSet()
    missing = [n for n in names if not cset.contains(n)]
    if missing:
        raise DataError(f"coordinates {missing} are not free coordinates of the Moco model")
    return {n: cset.get(n).getAbsolutePathString() for n in names}


@contextlib.contextmanager
def _time_cap(folder, seconds):
    """Stop Moco after ``seconds`` of wall time the way Moco offers: by deleting the
    'delete_this_to_stop_optimization' file it writes into the working folder (the solve
    then ends with IPOPT's User_Requested_Stop and its last iterate). A separate process
    deletes it: the solve holds Python's interpreter lock, so no thread here would run."""
    if seconds is None:
        yield
        return
    pattern = shlex.quote(os.path.abspath(folder)) + "/delete_this_to_stop_optimization*"
    timer = subprocess.Popen(["/bin/sh", "-c", f"sleep {float(seconds)!r} && rm -f {pattern}"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        yield
    finally:
        timer.kill()
        timer.wait()


def _array(value):
    """numpy array of a SimTK Vector/Matrix (or an array the bindings already gave)."""
    return np.asarray(value.to_numpy() if hasattr(value, "to_numpy") else value, float)


def _trajectory(solution, names, kind):
    labels = list(getattr(solution, f"get{kind[:-1]}Names")())
    matrix = _array(getattr(solution, f"get{kind}Trajectory")())
    return {n: matrix[:, labels.index(n)] for n in names if n in labels}


def _solver(study, mesh_intervals, tolerance, max_iterations, ipopt_print_level=0,
            multibody_dynamics_mode="explicit", threads=None, sparsity_detection=None):
    solver = study.initCasADiSolver()
    if sparsity_detection is not None:
        solver.set_optim_sparsity_detection(str(sparsity_detection))
    solver.set_num_mesh_intervals(int(mesh_intervals))
    solver.set_optim_convergence_tolerance(float(tolerance))
    solver.set_optim_constraint_tolerance(float(tolerance))
    solver.set_optim_max_iterations(int(max_iterations))
    solver.set_multibody_dynamics_mode(str(multibody_dynamics_mode))
    if threads is not None:
        solver.set_parallel(int(threads))
    # Moco passes IPOPT's print level on only at verbosity 2 (0: nothing, not even a summary)
    solver.set_verbosity(2 if ipopt_print_level else 0)
    solver.set_optim_ipopt_print_level(int(ipopt_print_level))
    return solver


def _threads(threads):
    """Threads Moco's solver evaluates with: ``parallel`` 0 -> 1, 1 (or unset and no
    OPENSIM_MOCO_PARALLEL) -> all hardware threads, n > 1 -> n."""
    value = threads if threads is not None else int(os.environ.get("OPENSIM_MOCO_PARALLEL", 1))
    return os.cpu_count() if value == 1 else max(int(value), 1)


def _report(solution, solver_wall, total_wall, n_variables):
    return dict(status=str(solution.getStatus()), success=bool(solution.success()),
                iterations=int(solution.getNumIterations()), objective=float(
                    solution.getObjective()), solver_wall_time=float(solver_wall),
                wall_time=float(total_wall), moco_solver_duration=float(
                    solution.getSolverDuration()), n_variables=int(n_variables))


def _iteration_summary(log_path):
    """Last IPOPT iterate and counts from the log: what a capped solve had reached."""
    lines = ipopt_iterations(log_path) if os.path.isfile(log_path) else []
    if not lines:
        return {}
    last = lines[-1]
    return dict(last_inf_pr=last["inf_pr"], last_inf_du=last["inf_du"],
                last_objective=last["objective"], restoration_iterations=sum(
                    r["restoration"] for r in lines),
                full_steps=sum(r["alpha_pr"] == 1.0 for r in lines),
                logged_iterations=len(lines))


def _n_variables(guess):
    n = guess.getNumTimes() * (guess.getNumStates() + guess.getNumControls()
                               + guess.getNumMultipliers() + guess.getNumDerivatives())
    return n + guess.getNumParameters()


def track(model_path, coordinate_names, time_s, q, u, load_bodies, loads, *,
          mesh_intervals=20, residuals=("pelvis_tilt", "pelvis_list", "pelvis_rotation",
                                        "pelvis_tx", "pelvis_ty", "pelvis_tz"),
          coordinate_weights=None, joint_optimal_force=100.0, residual_optimal_force=1.0,
          joint_effort_weight=0.01, residual_effort_weight=0.1, residual_max_control=None,
          tolerance=1e-6, max_iterations=500, max_seconds=None, log_path=None,
          ipopt_print_level=0, multibody_dynamics_mode="explicit", threads=None,
          sparsity_detection=None):
    """Torque-driven Moco tracking of ``q`` (n, len(coordinate_names); rad, m, at ``time_s``).

    Cost: sum_i w_i (q_i - q_exp,i)^2 + effort, integrated over the cycle
    (``coordinate_weights``: per coordinate, default 1); effort: ``joint_effort_weight``
    times the squared joint controls (torque / ``joint_optimal_force``) plus
    ``residual_effort_weight`` times the squared residual controls (force in N or N m /
    ``residual_optimal_force``; residual controls within +-``residual_max_control``,
    default +-1000 N / ``residual_optimal_force``). Initial guess: ``q`` and ``u`` (rad/s,
    m/s), zero controls. Solver: ``multibody_dynamics_mode`` ("explicit" or "implicit"),
    ``threads`` (Moco's ``parallel``; None: Moco's default, every hardware thread),
    ``sparsity_detection`` (None: Moco's default "none"; "random", "initial-guess"),
    ``ipopt_print_level`` (5: IPOPT's iteration lines in the log, summarized in the report
    as ``last_inf_pr``, ``last_inf_du``, ``restoration_iterations``). Caps:
    ``max_iterations``, ``max_seconds`` (wall time of the solve). Returns the
    solver report (with ``threads``) plus ``time``, ``coordinates`` and ``speeds`` (n_points, n_coordinates)
    and ``actuator_forces`` (n_points, n_coordinates; pelvis ones are the residuals).
    """
    t_start = time.perf_counter()
    time_s, q, u = (np.asarray(v, float) for v in (time_s, q, u))
    names = list(coordinate_names)
    weights = dict(coordinate_weights or {})
    with tempfile.TemporaryDirectory() as folder:
        path = write_model(model_path, folder)
        xml = _write_loads(folder, time_s, load_bodies, loads)
        model = opensim.Model(path)
        paths = _coordinate_paths(model, names)
        if model.getCoordinateSet().getSize() != len(names):
            extra = [model.getCoordinateSet().get(i).getName()
                     for i in range(model.getCoordinateSet().getSize())]
            raise DataError(f"the Moco model's coordinates {extra} are not {names}")
        for n in names:
            act = opensim.CoordinateActuator(n)
            act.setName(f"tau_{n}")
            strength = residual_optimal_force if n in residuals else joint_optimal_force
            act.setOptimalForce(float(strength))
            bound = (residual_max_control or 1e3 / strength) if n in residuals else 10.0
            act.setMinControl(-float(bound))
            act.setMaxControl(float(bound))
            model.addForce(act)
        model.finalizeConnections()
        processor = opensim.ModelProcessor(model)
        processor.append(opensim.ModOpAddExternalLoads(xml))
        study = opensim.MocoStudy()
        problem = study.updProblem()
        problem.setModelProcessor(processor)
        problem.setTimeBounds(float(time_s[0]), float(time_s[-1]))
        for k, n in enumerate(names):
            lo, hi = q[:, k].min(), q[:, k].max()
            margin = 0.35 + 0.5 * (hi - lo)
            problem.setStateInfo(paths[n] + "/value", [float(lo - margin), float(hi + margin)])
            problem.setStateInfo(paths[n] + "/speed", [-50.0, 50.0])
        tracking = opensim.MocoStateTrackingGoal("state_tracking", 1.0)
        tracking.setReference(opensim.TableProcessor(
            _table(time_s, [paths[n] + "/value" for n in names], q)))
        for n in names:
            tracking.setWeightForState(paths[n] + "/value", float(weights.get(n, 1.0)))
        problem.addGoal(tracking)
        effort = opensim.MocoControlGoal("control_effort", 1.0)
        for n in names:
            effort.setWeightForControl(f"/forceset/tau_{n}", float(
                residual_effort_weight if n in residuals else joint_effort_weight))
        problem.addGoal(effort)
        solver = _solver(study, mesh_intervals, tolerance, max_iterations, ipopt_print_level,
                         multibody_dynamics_mode, threads, sparsity_detection)
        guess = solver.createGuess()
        gt = _array(guess.getTimeMat()).ravel()
        for k, n in enumerate(names):
            guess.setState(paths[n] + "/value", opensim.Vector(
                [float(v) for v in np.interp(gt, time_s, q[:, k])]))
            guess.setState(paths[n] + "/speed", opensim.Vector(
                [float(v) for v in np.interp(gt, time_s, u[:, k])]))
        solver.setGuess(guess)
        n_variables = _n_variables(guess)
        t0 = time.perf_counter()
        log = log_path or os.path.join(folder, "moco.log")
        folder_of_log = os.path.dirname(os.path.abspath(log))
        with console_to(log, folder_of_log), _time_cap(folder_of_log, max_seconds):
            solution = study.solve()
        solver_wall = time.perf_counter() - t0
        if not solution.success():
            solution.unseal()
        values = _trajectory(solution, [paths[n] + "/value" for n in names], "States")
        speeds = _trajectory(solution, [paths[n] + "/speed" for n in names], "States")
        controls = _trajectory(solution, [f"/forceset/tau_{n}" for n in names], "Controls")
        report = _report(solution, solver_wall, time.perf_counter() - t_start, n_variables)
        report.update(_iteration_summary(log), threads=_threads(threads))
    strength = np.array([residual_optimal_force if n in residuals else joint_optimal_force
                         for n in names])
    return dict(report, time=_array(solution.getTimeMat()).ravel(),
                coordinate_names=names,
                coordinates=np.column_stack([values[paths[n] + "/value"] for n in names]),
                speeds=np.column_stack([speeds[paths[n] + "/speed"] for n in names]),
                actuator_forces=np.column_stack([controls[f"/forceset/tau_{n}"]
                                                 for n in names]) * strength,
                residual_names=[n for n in names if n in residuals])


def inverse(model_path, muscle_names, coordinate_names, time_s, q, load_bodies, loads, *,
            mesh_intervals=20, muscle_coordinates=("hip_flexion_r", "knee_angle_r",
                                                    "ankle_angle_r"),
            reserve_optimal_force=1.0, actuator_optimal_force=1000.0, tolerance=1e-6,
            max_iterations=500, max_seconds=None, log_path=None, passive_fiber_forces=True):
    """MocoInverse of ``muscle_names`` (kept from the model's ForceSet; DeGrooteFregly2016
    muscles, rigid tendons, passive fibre forces on) with the kinematics ``q`` prescribed
    (n, len(coordinate_names); rad, m, at ``time_s``; every coordinate the Moco model keeps
    must be among ``coordinate_names``, coupled ones consistent with their couplers, which
    are kept) and the given external loads.

    Reserve actuators of ``reserve_optimal_force`` on ``muscle_coordinates``; every other
    coordinate gets an actuator of ``actuator_optimal_force`` (cheap: its squared control
    costs (moment / actuator_optimal_force)^2). Cost: Moco's sum of squared excitations and
    controls, integrated. Caps: ``max_iterations``, ``max_seconds``. Returns the solver report plus ``time``, ``activations`` (n_points,
    n_muscles) and ``reserves`` (n_points, len(muscle_coordinates); N m).
    """
    t_start = time.perf_counter()
    time_s, q = np.asarray(time_s, float), np.asarray(q, float)
    names, muscle_names = list(coordinate_names), list(muscle_names)
    with tempfile.TemporaryDirectory() as folder:
        path = write_model(model_path, folder, keep_forces=muscle_names, keep_couplers=True)
        xml = _write_loads(folder, time_s, load_bodies, loads)
        model = opensim.Model(path)
        cset = model.getCoordinateSet()
        present = [cset.get(i).getName() for i in range(cset.getSize())]
        missing = [n for n in present if n not in names]
        if missing:
            raise DataError(f"no kinematics given for coordinates {missing} of {model_path}")
        keep = [names.index(n) for n in present]
        names, q = present, q[:, keep]
        paths = _coordinate_paths(model, names)
        cs = model.getConstraintSet()
        dependent = {opensim.CoordinateCouplerConstraint.safeDownCast(cs.get(i))
                     .getDependentCoordinateName() for i in range(cs.getSize())
                     if cs.get(i).getConcreteClassName() == "CoordinateCouplerConstraint"}
        for n in names:
            if n in dependent:     # moved by its coupler
                continue
            act = opensim.CoordinateActuator(n)
            act.setName(f"tau_{n}")
            strength = reserve_optimal_force if n in muscle_coordinates else \
                actuator_optimal_force
            act.setOptimalForce(float(strength))
            act.setMinControl(-1e3 / strength)
            act.setMaxControl(1e3 / strength)
            model.addForce(act)
        model.finalizeConnections()
        processor = opensim.ModelProcessor(model)
        processor.append(opensim.ModOpAddExternalLoads(xml))
        processor.append(opensim.ModOpIgnoreTendonCompliance())
        processor.append(opensim.ModOpReplaceMusclesWithDeGrooteFregly2016())
        if not passive_fiber_forces:
            processor.append(opensim.ModOpIgnorePassiveFiberForcesDGF())
        study = opensim.MocoInverse()
        study.setModel(processor)
        study.setKinematics(opensim.TableProcessor(
            _table(time_s, [paths[n] + "/value" for n in names], q)))
        study.set_initial_time(float(time_s[0]))
        study.set_final_time(float(time_s[-1]))
        study.set_mesh_interval(float(time_s[-1] - time_s[0]) / int(mesh_intervals))
        study.set_kinematics_allow_extra_columns(True)
        study.set_convergence_tolerance(float(tolerance))
        study.set_constraint_tolerance(float(tolerance))
        study.set_max_iterations(int(max_iterations))
        t0 = time.perf_counter()
        log = log_path or os.path.join(folder, "moco.log")
        folder_of_log = os.path.dirname(os.path.abspath(log))
        with console_to(log, folder_of_log), _time_cap(folder_of_log, max_seconds):
            result = study.solve()
        solver_wall = time.perf_counter() - t0
        solution = result.getMocoSolution()
        if not solution.success():
            solution.unseal()
        n_points = solution.getNumTimes()
        n_variables = n_points * (solution.getNumStates() + solution.getNumControls()
                                  + solution.getNumMultipliers()
                                  + solution.getNumDerivatives()) + solution.getNumParameters()
        forces = model.getForceSet()
        activation_paths = [forces.get(m).getAbsolutePathString() + "/activation"
                            for m in muscle_names]
        states = _trajectory(solution, activation_paths, "States")
        controls = _trajectory(solution, [f"/forceset/tau_{n}" for n in muscle_coordinates],
                               "Controls")
        missing = [p for p in activation_paths if p not in states]
        if missing:
            raise OpenSimError(f"MocoInverse solution has no states {missing}")
        report = _report(solution, solver_wall, time.perf_counter() - t_start, n_variables)
        report["moco_variables_note"] = ("times x (states + controls + multipliers + "
                                         "derivatives); the prescribed kinematics are "
                                         "not variables")
    return dict(report, time=_array(solution.getTimeMat()).ravel(), muscle_names=muscle_names,
                activations=np.column_stack([states[p] for p in activation_paths]),
                reserves=np.column_stack([controls[f"/forceset/tau_{n}"]
                                          for n in muscle_coordinates]) * reserve_optimal_force,
                reserve_names=list(muscle_coordinates))
