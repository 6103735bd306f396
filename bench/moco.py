"""nmsm against OpenSim Moco on the same problems, in one run, on this machine.

    PYTHONPATH=. python bench/moco.py [--meshes 20 50] [--moco-max-iterations 500]
                                      [--moco-max-seconds 1800] [--moco-threads N]
                                      [--skip-inverse] [--output bench/measured/moco.json]

1. Torque-driven tracking of the sample gait cycle (gait_1, 29 free coordinates of the
   full-body model, both feet loaded by the measured ground reactions): ``nmsm.ocp.track``
   in this process against a Moco ``MocoStudy`` (MocoStateTrackingGoal + MocoControlGoal,
   Hermite-Simpson, finite-difference derivatives with Moco's sparsity detection,
   quasi-Newton Hessian, the settings of ``MOCO_TRACK``, Moco's default threads unless
   ``--moco-threads``) in the OpenSim worker, at each mesh size; both IPOPT with MUMPS
   and the same convergence and constraint tolerance (1e-6). A Moco solve stopped by
   ``--moco-max-seconds`` is reported with its last iterate (tracking RMSE, residuals,
   constraint violation and dual infeasibility from its IPOPT log).
2. Muscle-driven, prescribed kinematics: MocoInverse of the 9 right-leg muscles of
   UF_Subject_3_reduced_muscles.osim (rigid tendons, DeGrooteFregly2016 curves, weak
   reserves on hip flexion, knee and ankle, cheap actuators on every other coordinate)
   against nmsm's static optimization of the same muscles on the same cycle (OpenSim
   muscle geometry, nmsm inverse dynamics, per-frame QPs, and the one-NLP elastic-tendon
   variant).

Prints per problem: variables, iterations, wall time, tracking RMSE, max residuals and the
ratio Moco / nmsm (wall times measured in this run), and writes them with the machine's
calibration loop time to the results file (default bench/measured/moco.json), which the
book's speed page reads. The formulations differ where the tools differ; the results file
lists the differences next to the numbers.
"""
from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "measured" / "moco.json"
TOLERANCE = 1e-6
COORDINATE_ERROR_DEG = 2.0      # nmsm's default allowable errors, used as Moco's weights
TRANSLATION_ERROR_M = 0.01
# Moco's torque-driven set-up, as a Moco user would write it (see moco.track): joint
# torques of 100 N m optimal force (controls within +-10), a small effort on them; pelvis
# residual actuators of 100 N (N m) optimal force, controls within +-10 (+-1000 N), their
# effort weight 1000 per control^2 = 0.1 per N^2 (the residual penalty); explicit multibody
# dynamics (Moco's default; implicit was measured worse: see the results file's notes);
# Moco's sparsity detection ("random") for its finite-difference derivatives.
MOCO_TRACK = dict(joint_optimal_force=100.0, joint_effort_weight=0.01,
                  residual_optimal_force=100.0, residual_max_control=10.0,
                  residual_effort_weight=1000.0, multibody_dynamics_mode="explicit",
                  sparsity_detection="random")


def calibration_loop() -> float:
    """Seconds of the project's calibration loop (:func:`nmsm.book.calibration_loop_seconds`:
    ``exec`` of the sum of squares to 10^7 in a fresh interpreter), measured now."""
    from nmsm.book import calibration_loop_seconds

    return calibration_loop_seconds()


def _rmse_deg_cm(model, q, ref):
    """Max RMSE of rotational coordinates (deg) and of translations (cm), columns = free."""
    rmse = np.sqrt(np.mean((q - ref) ** 2, axis=0))
    return float(np.degrees(rmse[model.rotational].max())), \
        float(100 * rmse[~model.rotational].max())


def _measured_inputs(tm, data):
    """Free coordinates, speeds (quintic spline, as OpenSim ID) and the loads both tools
    get: the measured reactions, zero where a foot's force is below nmsm's 10 N contact
    threshold."""
    from nmsm.ocp.data import loads_from_reactions, spline_derivatives, split_loads

    t = data.time - data.time[0]
    qf = tm.free_from_full(data.coordinates)
    _, u, _ = spline_derivatives(t, qf)
    nb = len(data.load_bodies)
    G, P = split_loads(data.loads, nb)
    contact = np.column_stack([np.linalg.norm(G[:, 6 * k:6 * k + 3], axis=1) > 10.0
                               for k in range(nb)])
    loads = loads_from_reactions(G * np.repeat(contact, 6, axis=1), P, nb)
    return qf, u, loads


def torque_driven(model, tm, data, meshes, moco_max_iterations, moco_max_seconds=None,
                  moco_threads=None):
    """Both tools on the torque-driven tracking at each mesh size; returns the rows."""
    from nmsm import ocp, opensim_bridge
    from nmsm.errors import SolverError
    from nmsm.ocp.data import resample

    qf, u, loads = _measured_inputs(tm, data)
    weights = {c: (1 / np.radians(COORDINATE_ERROR_DEG) ** 2 if rot else
                   1 / TRANSLATION_ERROR_M ** 2) for c, rot in zip(tm.free, tm.rotational)}
    rows = []
    for N in meshes:
        t0 = time.perf_counter()
        try:
            r = ocp.track(tm, data, mesh_intervals=N, show_progress=False)
        except SolverError as error:
            print(f"nmsm, mesh {N}: {error}")
            continue
        nmsm_wall = time.perf_counter() - t0
        s, m = r.solver, r.metrics
        nmsm = dict(n_variables=s["n_variables"], iterations=s["iterations"],
                    status=s["status"], wall_time=nmsm_wall, solver_wall_time=s["wall_time"],
                    build_time=s["build_time"],
                    max_coordinate_rmse_deg=m["max_coordinate_rmse_deg"],
                    max_translation_rmse_cm=100 * m["max_translation_rmse_m"],
                    max_residual_force=m["max_residual_force"],
                    max_residual_moment=m["max_residual_moment"],
                    ground_reaction_rmse_percent_bw=m["ground_reaction_rmse_percent_bw"])
        t0 = time.perf_counter()
        mo = opensim_bridge.call("moco.track", str(model), tm.free, data.time, qf, u,
                                 data.load_bodies, loads, mesh_intervals=N,
                                 coordinate_weights=weights, tolerance=TOLERANCE,
                                 max_iterations=moco_max_iterations,
                                 max_seconds=moco_max_seconds, threads=moco_threads,
                                 ipopt_print_level=5, log_path=str(
                                     Path(tempfile.mkdtemp()) / "moco_track.log"),
                                 **MOCO_TRACK)
        moco_wall = time.perf_counter() - t0
        ref = resample(data.time - data.time[0], qf, mo["time"] - data.time[0])
        deg, cm = _rmse_deg_cm(tm, mo["coordinates"], ref)
        res = np.abs(mo["actuator_forces"][:, :len(tm.residual)])
        rot = tm.rotational[tm.residual_index]
        moco = dict(n_variables=mo["n_variables"], iterations=mo["iterations"],
                    status=mo["status"], converged=mo["success"], wall_time=moco_wall,
                    solver_wall_time=mo["solver_wall_time"], max_coordinate_rmse_deg=deg,
                    max_translation_rmse_cm=cm,
                    max_residual_force=float(res[:, ~rot].max()),
                    max_residual_moment=float(res[:, rot].max()),
                    ground_reaction_rmse_percent_bw=0.0, threads=mo["threads"],
                    **{k: mo[k] for k in ("last_inf_pr", "last_inf_du",
                                          "restoration_iterations") if k in mo})
        row = dict(problem="torque-driven tracking", mesh_intervals=N, nmsm=nmsm, moco=moco,
                   ratio=moco_wall / nmsm_wall, calibration_loop_seconds=calibration_loop())
        rows.append(row)
        print_row(row)
    return rows


def print_row(row):
    print(f"{row['problem']}, mesh {row['mesh_intervals']} intervals:")
    for tool in ("nmsm", "moco"):
        d = row[tool]
        line = (f"  {tool:5s} {d['n_variables']:6d} variables, {d['iterations']:4d} iterations "
                f"({d['status']}), wall {d['wall_time']:7.1f} s (solver "
                f"{d['solver_wall_time']:.1f} s)")
        if "max_coordinate_rmse_deg" in d:
            line += (f"; RMSE <= {d['max_coordinate_rmse_deg']:.2f} deg / "
                     f"{d['max_translation_rmse_cm']:.2f} cm; residuals <= "
                     f"{d['max_residual_force']:.1e} N / {d['max_residual_moment']:.1e} N m")
        if "max_reserve" in d:
            line += f"; max |reserve| {d['max_reserve']:.2f} N m"
        if "moment_rmse" in d:
            line += f", muscle moment RMSE {d['moment_rmse']:.2e} N m"
        print(line)
        if "last_inf_pr" in d:
            print(f"        {d['threads']} threads; last iterate: constraint violation "
                  f"{d['last_inf_pr']:.2e}, dual infeasibility {d['last_inf_du']:.2e}, "
                  f"{d['restoration_iterations']} restoration iterations")
    print(f"  ratio Moco / nmsm (wall): {row['ratio']:.1f}")


def muscle_driven(model_path, tm, data, mesh, moco_max_iterations, moco_max_seconds=None):
    """MocoInverse of the 9-muscle right leg against nmsm's static optimization (rigid and
    elastic tendons) on the same kinematics and loads; returns the rows."""
    from nmsm import opensim_bridge, samples
    from nmsm import static_optimization as so
    from nmsm.datasets import uf_subject_3
    from nmsm.muscle import MuscleParameters
    from nmsm.ocp.data import resample, spline_derivatives
    from nmsm.reference_files import read_osimx_parameters

    muscles_model = uf_subject_3() / "models" / "UF_Subject_3_reduced_muscles.osim"
    ncp = samples.sample_data("reference_ncp")
    names, coords = list(ncp.muscles), list(ncp.coordinates)
    qf, u, loads = _measured_inputs(tm, data)
    t = data.time - data.time[0]
    rows = []

    # nmsm: geometry from OpenSim (one worker round trip), ID from nmsm.dynamics, SO
    # both tools get the parameters the reference MTP + NCP calibrated (4 synergies)
    osimx = (uf_subject_3() / "reference_results" / "ncp" / "NCPResultsV2"
             / "UF_Subject_3_reduced_muscles_mtp_ncp.osimx")
    params = read_osimx_parameters(osimx, MuscleParameters.from_osim(muscles_model, names))
    calibrated = Path(tempfile.mkdtemp()) / "UF_Subject_3_reduced_muscles_calibrated.osim"
    (calibrated.parent / "Geometry").symlink_to(muscles_model.parent / "Geometry")
    opensim_bridge.call("mtp.write_muscle_parameters", str(muscles_model), str(calibrated), {
        n: dict(optimal_fiber_length=float(params.optimal_fiber_length[i]),
                tendon_slack_length=float(params.tendon_slack_length[i]),
                max_isometric_force=float(params.max_isometric_force[i]))
        for i, n in enumerate(names)})
    muscles_model = calibrated
    t0 = time.perf_counter()
    q_full, u_full, a_full = tm.full(qf, u, spline_derivatives(t, qf)[2])
    lengths, arms = opensim_bridge.call("muscle_geometry", str(muscles_model), q_full, names,
                                        coords)
    velocities = spline_derivatives(t, lengths)[1]
    tau = tm.moments(qf, u, spline_derivatives(t, qf)[2], loads)
    target = tau[:, [tm.index[c] for c in coords]]
    geometry_wall = time.perf_counter() - t0
    t0 = time.perf_counter()
    rigid = so.static_optimization(data.time, lengths, velocities, arms, target, params,
                                   coords, reserve_optimal_moment=1.0)
    rigid_wall = time.perf_counter() - t0
    t0 = time.perf_counter()
    elastic = so.elastic_static_optimization(data.time, lengths, velocities, arms, target,
                                             params, coords, reserve_optimal_moment=1.0)
    elastic_wall = time.perf_counter() - t0

    # Moco: every coordinate of its model prescribed (the patellae from their couplers, the
    # toes, unlocked in this model, at the scaled model's locked angle)
    t0 = time.perf_counter()
    mo = opensim_bridge.call("moco.inverse", str(muscles_model), names,
                             tm.skeleton.coordinate_names, data.time, q_full,
                             data.load_bodies, loads, mesh_intervals=mesh,
                             muscle_coordinates=coords, tolerance=TOLERANCE,
                             max_iterations=moco_max_iterations,
                             max_seconds=moco_max_seconds, passive_fiber_forces=False,
                             log_path=str(calibrated.parent / "moco_inverse.log"))
    moco_wall = time.perf_counter() - t0
    moco_act = mo["activations"]
    loop = calibration_loop()
    rmse = lambda x: float(np.sqrt(np.mean(np.square(x))))  # noqa: E731
    moco = dict(n_variables=mo["n_variables"], iterations=mo["iterations"],
                status=mo["status"], converged=mo["success"], wall_time=moco_wall,
                solver_wall_time=mo["solver_wall_time"],
                max_reserve=float(np.abs(mo["reserves"]).max()), mesh_points=len(mo["time"]))
    for label, result, wall, extra in (
            ("static optimization, rigid tendons (101 frame QPs)", rigid, rigid_wall, {}),
            ("static optimization, elastic tendons (one NLP)", elastic, elastic_wall,
             dict(iterations=elastic.iterations, status=elastic.solver_status,
                  solver_wall_time=elastic.solve_seconds))):
        act_at_moco = resample(t, result.activation, mo["time"] - data.time[0], "linear")
        nmsm = dict(n_variables=result.activation.size + result.reserve_moment.size,
                    iterations=extra.get("iterations", 0), status=extra.get("status", "QP"),
                    wall_time=geometry_wall + wall,
                    solver_wall_time=extra.get("solver_wall_time", wall),
                    geometry_and_inverse_dynamics_time=geometry_wall,
                    max_reserve=float(np.abs(result.reserve_moment).max()),
                    moment_rmse=rmse(result.moment_error),
                    activation_rmse_vs_moco=rmse(act_at_moco - moco_act))
        row = dict(problem=f"muscle-driven, prescribed kinematics: MocoInverse vs nmsm {label}",
                   mesh_intervals=mesh, nmsm=nmsm, moco=moco,
                   ratio=moco_wall / nmsm["wall_time"], calibration_loop_seconds=loop)
        rows.append(row)
        print_row(row)
        print(f"  activation RMSE nmsm vs Moco (9 muscles, Moco's mesh points): "
              f"{nmsm['activation_rmse_vs_moco']:.3f}")
    return rows


# What was measured while choosing MOCO_TRACK (mesh 20, 1 thread, IPOPT print level 5,
# each solve stopped after 180-240 s; calibration loop 3.5 s, load average ~13 on 2 cores)
NOTES = [
    "in its first iterations Moco's IPOPT log shows no infeasibility, no restoration "
    "phase and no oscillation: full steps, the constraint violation falling from 392 at the guess (tracked "
    "coordinates and speeds, zero torques) to 0.4 in 6 iterations; the cost is per "
    "iteration: 5.3 s of CPU per constraint Jacobian (finite differences through OpenSim), "
    "about 8 s of CPU per iteration, with a limited-memory Hessian that needs many iterations",
    "residuals of 1 N optimal force (controls within +-1000) and Moco's default sparsity: 7 "
    "iterations in 180 s, objective gradient 1.15 s of CPU per evaluation, worst joint "
    "angle RMSE 4.3 deg at the last iterate",
    "residuals of 100 N optimal force (controls within +-10) and sparsity detection "
    "'random': 6 iterations in 240 s, objective gradient 0.41 s of CPU per evaluation, "
    "worst joint angle RMSE 2.5 deg, constraint violation 0.40 at the last iterate",
    "the same with implicit multibody dynamics: the first step raises the objective from "
    "0.0015 to 2,107, worst joint angle RMSE 17.8 deg after 6 iterations (constraint "
    "violation 1.28): explicit dynamics kept",
    "with these settings, 2 threads, stopped after 1,800 s: 39 iterations; IPOPT's barrier "
    "parameter reached its floor (1e-11) by iteration 13, the objective fell to 1.88 at "
    "iteration 32 with the constraint violation at 2.9e-4, then h-type steps of the filter "
    "line search raised it to 22.4 (constraint violation 0.25): the limited-memory "
    "Hessian does not settle; 88 % of the wall time went into the finite-difference "
    "constraint Jacobians (6.6 s of CPU, 40 s of wall time each on the loaded machine)",
]

DIFFERENCES = {
    "torque-driven tracking": [
        "nmsm: triple-integrator collocation (jerk controls) at N+1 nodes, exact first and "
        "second derivatives assembled node by node; Moco: Hermite-Simpson at 2N+1 points, "
        "finite-difference Jacobians (with Moco's 'random' sparsity detection), "
        "limited-memory Hessian (Moco's default), explicit multibody dynamics",
        "nmsm: pelvis residuals constrained to zero, ground reactions are controls tracked "
        "to the measured ones, periodic cycle; Moco: measured reactions applied as "
        "ExternalLoads, pelvis residual actuators (100 N or N m optimal force, bounded to +-1000) "
        "penalized (weight 0.1 per N^2), no periodicity; Moco's initial guess: the tracked "
        "coordinates and their speeds, zero controls",
        "cost: nmsm tracks coordinates (2 deg, 1 cm), joint moments to inverse dynamics "
        "(10 N m), reactions and jerk; Moco tracks coordinates with the same allowable "
        "errors as weights plus a small joint-torque effort",
        "Moco's model: locked joints welded at their locked pose, the patellae welded at the "
        "default pose (0.08 kg each; nmsm moves them with their couplers), knee adduction "
        "a constant rotation",
    ],
    "muscle-driven": [
        "MocoInverse: one NLP over the cycle with activation dynamics (excitations as "
        "controls), DeGrooteFregly2016 curves from the calibrated parameters, rigid "
        "tendons, passive fibre forces off (with them, these parameters leave the fibres "
        "so long that Moco's passive curve needs reserves beyond 1000 N m: the problem is "
        "infeasible), the full body's prescribed kinematics (patellae through their "
        "couplers), cost: integral of squared excitations and reserve controls",
        "nmsm: static optimization of the three joint moments (hip flexion, knee, ankle) of "
        "the nmsm inverse dynamics, per frame (rigid tendons, nmsm's muscle curves with "
        "its passive fibre force, cost "
        "sum of squared activations + squared reserves / (1 N m)^2), or one NLP with "
        "elastic tendons; no activation dynamics",
        "Moco's actuators on the other coordinates (strength 1000 N m) absorb the muscles' "
        "moments about hip adduction, hip rotation and subtalar, which nmsm's static "
        "optimization does not constrain",
    ],
}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", type=int, nargs="+", default=[20, 50])
    parser.add_argument("--inverse-mesh", type=int, default=50,
                        help="MocoInverse mesh intervals (default 50)")
    parser.add_argument("--moco-max-iterations", type=int, default=300)
    parser.add_argument("--moco-max-seconds", type=float, default=1800.0,
                        help="wall-time cap of each Moco solve (default 1800 s); a capped "
                             "solve is reported as not converged")
    parser.add_argument("--skip-inverse", action="store_true",
                        help="no muscle-driven comparison; its rows of an existing results "
                             "file are kept")
    parser.add_argument("--moco-threads", type=int, default=None,
                        help="Moco's parallel setting (default: unset, Moco uses every "
                             "hardware thread); nmsm runs serially")
    parser.add_argument("--skip-tracking", action="store_true",
                        help="only the muscle-driven comparison; the tracking rows of an "
                             "existing results file are kept")
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args()

    from nmsm import ocp, opensim_bridge
    from nmsm.runtime import atomic_write

    loop = calibration_loop()
    print(f"calibration loop {loop:.2f} s (about 1 s on a fast machine)")
    model, data = ocp.load_sample_gait_data()
    tm = ocp.TorqueDrivenModel(model, data.load_bodies)
    print(f"gait_1: {len(tm.free)} free coordinates ({len(tm.residual)} pelvis), loads on "
          f"{data.load_bodies}, {data.duration:.2f} s; OpenSim "
          f"{opensim_bridge.call('version')}")
    import casadi

    rows = []
    if args.skip_tracking and args.output.is_file():
        rows = [r for r in json.loads(args.output.read_text())["rows"]
                if not r["problem"].startswith("muscle-driven")]
    if args.skip_inverse and args.output.is_file():
        rows = [r for r in json.loads(args.output.read_text())["rows"]
                if r["problem"].startswith("muscle-driven")]

    def write():
        """The results so far (rewritten after every problem: a partial run keeps them)."""
        out = dict(calibration_loop_seconds=loop, after_seconds=calibration_loop(),
                   machine=dict(processor=platform.processor(),
                                python=platform.python_version(), casadi=casadi.__version__),
                   tolerance=TOLERANCE, rows=rows, differences=DIFFERENCES,
                   moco_track_settings=MOCO_TRACK, moco_track_notes=NOTES,
                   command="python bench/moco.py --meshes " + " ".join(map(str, args.meshes))
                   + ("" if args.skip_inverse else f" --inverse-mesh {args.inverse_mesh}")
                   + f" --moco-max-iterations {args.moco_max_iterations} --moco-max-seconds "
                   f"{args.moco_max_seconds:g}"
                   + ("" if args.moco_threads is None else f" --moco-threads {args.moco_threads}")
                   + (" --skip-inverse" if args.skip_inverse else ""))
        with atomic_write(args.output) as fh:
            json.dump(out, fh, indent=1, default=float)

    # smallest mesh first, then the muscle-driven comparison, then the larger meshes
    meshes = [] if args.skip_tracking else sorted(args.meshes)
    caps = (args.moco_max_iterations, args.moco_max_seconds)
    rows += torque_driven(model, tm, data, meshes[:1], *caps, args.moco_threads)
    write()
    if not args.skip_inverse:
        rows += muscle_driven(model, tm, data, args.inverse_mesh, *caps)
        write()
    for N in meshes[1:]:
        rows += torque_driven(model, tm, data, [N], *caps, args.moco_threads)
        write()
    print(f"written {args.output}")


if __name__ == "__main__":
    main()
