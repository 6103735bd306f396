"""Full-body torque-driven and synergy-driven tracking of the sample gait cycle: wall time
and problem size.

Run: /work/venv/bin/python bench/ocp.py [mesh_intervals ...]   (default: 20 50 70; 70 is
about the size of the reference pipeline's 11k-variable problem). The last part repeats
both problems with modeled foot contact (personalized spring grids of both feet), then
verifies them and solves a design problem with modeled contact
(``bench/ocp.py contact-verification [mesh]`` runs only that part, default mesh 20;
``bench/ocp.py profile [mesh ...]`` prints where the time of the torque- and
synergy-driven tracking goes, default mesh 70, and writes bench/measured/ocp_profile.json).
For each mesh: variables, constraints, IPOPT iterations and status, NLP build and solve
time, and, as a reference measured in the same run, the time OpenSim's
InverseDynamicsSolver (in the worker) needs for one sweep over the same mesh nodes: the
solve time is printed as a multiple of it. For context (not measured here): the reference
pipeline's synergy-driven full-body tracking (about 11k variables, GPOPS-II + IPOPT/MA57,
finite differences) took 6.25 h; ``bench/moco.py`` runs OpenSim Moco on the same
torque-driven tracking side by side.
"""
from __future__ import annotations

import os
import re
import sys
import time



def main(meshes=(20, 50, 70)):
    from nmsm import ocp, opensim_bridge

    model, data = ocp.load_sample_gait_data()
    tm = ocp.TorqueDrivenModel(model, data.load_bodies)
    print(f"torque-driven tracking, {len(tm.free)} free coordinates ({len(tm.actuated)} "
          f"actuated, {len(tm.residual)} pelvis residuals), both feet loaded")
    for N in meshes:
        t0 = time.perf_counter()
        r = ocp.track(tm, data, mesh_intervals=N, show_progress=False)
        total = time.perf_counter() - t0
        s, m = r.solver, r.metrics
        q_full, u_full, a_full = tm.full(r.coordinates, r.speeds, r.accelerations)
        loads = []
        for k, body in enumerate(r.load_bodies):
            loads.append(dict(body=body, force=r.ground_reactions[:, 6 * k:6 * k + 3],
                              point=r.load_points[:, 3 * k:3 * k + 3],
                              torque=r.ground_reactions[:, 6 * k + 3:6 * k + 6]))
        sweeps = []
        for _ in range(3):
            _, elapsed = opensim_bridge.call("dynamics.timed_inverse_dynamics",
                                             str(model), q_full, u_full, a_full, loads)
            sweeps.append(elapsed)
        sweep = min(sweeps)
        print(f"mesh {N} intervals: {s['n_variables']} variables, {s['n_constraints']} "
              f"constraints; IPOPT {s['status']} in {s['iterations']} iterations, max "
              f"constraint violation {s['max_constraint_violation']:.1e}")
        print(f"  wall {total:.1f} s (NLP build {s['build_time']:.1f} s, build + solve "
              f"{s['wall_time']:.1f} s); one OpenSim ID sweep over the {N + 1} nodes: "
              f"{sweep * 1e3:.1f} ms -> solve = {s['wall_time'] / sweep:.0f} sweeps")
        print(f"  max coordinate RMSE {m['max_coordinate_rmse_deg']:.2f} deg, translations "
              f"{100 * m['max_translation_rmse_m']:.2f} cm, GRF RMSE "
              f"{m['ground_reaction_rmse_percent_bw']:.2f} % BW, pelvis residuals <= "
              f"{m['max_residual_force']:.1e} N / {m['max_residual_moment']:.1e} N m")
    print("reference pipeline (published, not measured here): 6.25 h for ~11k variables "
          f"= {6.25 * 3600 / max(total, 1e-9):.0f}x this run's last wall time")
    synergy_driven(tm, data, meshes)
    modeled_contact(tm, data, meshes)
    contact_verification_and_design(tm, data, min(meshes))


def synergy_driven(tm, data, meshes):
    """The same cycle, synergy-driven right leg (9 muscles, 4 fixed NCP synergies on hip
    flexion, knee and ankle; the other coordinates torque-driven), tracking the NCP
    synergy activations; reference measured in the same run: the torque-driven solve."""
    from nmsm import ocp

    t0 = time.perf_counter()
    muscles, commands = ocp.sample_muscle_actuation(4)
    print(f"synergy-driven tracking ({len(muscles.muscle_names)} muscles, "
          f"{muscles.n_synergies} synergies on {', '.join(muscles.coordinates)}); surrogate "
          f"fit {time.perf_counter() - t0:.1f} s")
    for N in meshes:
        torque = ocp.track(tm, data, mesh_intervals=N, show_progress=False)
        t0 = time.perf_counter()
        r = ocp.track(tm, data, mesh_intervals=N, show_progress=False, muscles=muscles,
                      synergy_activations=commands)
        total = time.perf_counter() - t0
        s, m = r.solver, r.metrics
        print(f"mesh {N} intervals: {s['n_variables']} variables, {s['n_constraints']} "
              f"constraints; IPOPT {s['status']} in {s['iterations']} iterations, max "
              f"constraint violation {s['max_constraint_violation']:.1e}")
        print(f"  wall {total:.1f} s (NLP build {s['build_time']:.1f} s) = "
              f"{s['wall_time'] / torque.solver['wall_time']:.1f}x the torque-driven solve "
              f"({torque.solver['wall_time']:.1f} s, {torque.solver['iterations']} iterations)")
        print(f"  max coordinate RMSE {m['max_coordinate_rmse_deg']:.2f} deg, translations "
              f"{100 * m['max_translation_rmse_m']:.2f} cm, GRF RMSE "
              f"{m['ground_reaction_rmse_percent_bw']:.2f} % BW, pelvis residuals <= "
              f"{m['max_residual_force']:.1e} N / {m['max_residual_moment']:.1e} N m, "
              f"muscle moment error <= {m['max_muscle_moment_error']:.1e} N m, activations "
              f"{m['min_activation']:.2f}-{m['max_activation']:.2f}, synergy activation RMSE "
              + ", ".join(f"{v:.3f}" for v in m["synergy_activation_rmse"]))


def modeled_contact(tm, data, meshes, coordinate_error_deg=1.5):
    """The same cycle with modeled foot contact: the spring grids of both feet, calibrated
    by GCP (quick stages) on the tracking model, give the ground reactions (no longer
    controls); torque-driven, then synergy-driven (4 synergies) at each mesh. Reference
    measured in the same run: the torque-driven solve with measured-GRF controls."""
    from nmsm import ocp

    t0 = time.perf_counter()
    gcp_results = ocp.sample_foot_contact(quick=True)
    calibration = time.perf_counter() - t0
    t0 = time.perf_counter()
    cm = ocp.ContactModel(tm, gcp_results)
    build = time.perf_counter() - t0
    print(f"modeled contact: GCP of both feet (quick stages) {calibration:.1f} s, force RMSE "
          + "; ".join(f"{r.grid.hindfoot_body} " + "/".join(f"{v:.1f}" for v in r.force_rmse)
                      + " N" for r in gcp_results)
          + f"; {cm.n_elements} elements; CasADi contact model {build:.1f} s")
    muscles, commands = ocp.sample_muscle_actuation(4)
    for N in meshes:
        torque = ocp.track(tm, data, mesh_intervals=N, show_progress=False)
        for label, extra in (("torque-driven", {}),
                             ("synergy-driven", dict(muscles=muscles,
                                                     synergy_activations=commands))):
            t0 = time.perf_counter()
            r = ocp.track(tm, data, mesh_intervals=N, contact=cm, show_progress=False,
                          coordinate_error_deg=coordinate_error_deg, **extra)
            total = time.perf_counter() - t0
            s, m = r.solver, r.metrics
            print(f"{label} with modeled contact, mesh {N} intervals: {s['n_variables']} "
                  f"variables, {s['n_constraints']} constraints; IPOPT {s['status']} in "
                  f"{s['iterations']} iterations, max constraint violation "
                  f"{s['max_constraint_violation']:.1e}")
            print(f"  wall {total:.1f} s (NLP build {s['build_time']:.1f} s) = "
                  f"{s['wall_time'] / torque.solver['wall_time']:.1f}x the torque-driven "
                  f"solve with measured-GRF controls ({torque.solver['wall_time']:.1f} s)")
            print(f"  max coordinate RMSE {m['max_coordinate_rmse_deg']:.2f} deg (allowable "
                  f"error {coordinate_error_deg} deg), translations "
                  f"{100 * m['max_translation_rmse_m']:.2f} cm, GRF RMSE "
                  f"{m['ground_reaction_rmse_percent_bw']:.2f} % BW, pelvis residuals <= "
                  f"{m['max_residual_force']:.1e} N / {m['max_residual_moment']:.1e} N m, "
                  f"periodicity q/u {m['periodicity_error_q']:.1e}/"
                  f"{m['periodicity_error_u']:.1e}, modeled GRF "
                  + "/".join(f"{v:.1e}" for v in m["periodicity_error_ground_reactions"])
                  + " N / N m")
            if extra:
                print(f"  muscle moment error <= {m['max_muscle_moment_error']:.1e} N m, "
                      f"activations {m['min_activation']:.2f}-{m['max_activation']:.2f}, "
                      "synergy activation RMSE "
                      + ", ".join(f"{v:.3f}" for v in m["synergy_activation_rmse"]))
            print("  force RMSE (N, x/y/z): " + "; ".join(
                f"{b} " + "/".join(f"{v:.1f}" for v in f) for b, f in
                m["ground_reaction_force_rmse"].items()) + " (at the experimental "
                "kinematics: " + "; ".join(
                f"{b} " + "/".join(f"{v:.0f}" for v in f) for b, f in
                m["experimental_kinematics_force_rmse"].items()) + ")")


def contact_verification_and_design(tm, data, mesh=20, coordinate_error_deg=1.5):
    """Verification and design with modeled foot contact on the sample cycle: the
    modeled-contact tracking (torque-driven, then synergy-driven with 4 synergies) is
    verified by tracking only its controls from the experimental motion with a perturbed
    final time (springs give the reactions; only pelvis_tx/tz start at the tracking's),
    with and without the tracking's mean forward speed; then the torque-driven design with
    the right ankle's plantarflexion capacity halved. Acceptance: coordinates within 1 deg
    (RMSE vs tracking), final time within 1 %, converged. Reference measured in the same
    run: the modeled-contact tracking solve."""
    import numpy as np

    from nmsm import ocp
    from nmsm.errors import SolverError

    t0 = time.perf_counter()
    cm = ocp.ContactModel(tm, ocp.sample_foot_contact(quick=True))
    print(f"verification and design with modeled contact (mesh {mesh}); GCP of both feet "
          f"and contact model {time.perf_counter() - t0:.1f} s, {cm.n_elements} elements")

    def report(label, result, reference, tracking_wall):
        s, m = result.solver, result.metrics
        diff = np.abs(result.coordinates - reference.coordinates)
        stages = [s.get("stage_1", {}), s]
        if "attempts" in s:     # every attempt of the verification, all stages
            wall, iterations = (sum(a.get(k, 0) for a in s["attempts"])
                                for k in ("wall_time", "iterations"))
        else:
            wall, iterations = (sum(st.get(k, 0) for st in stages)
                                for k in ("wall_time", "iterations"))
        print(f"{label}: {s['n_variables']} variables, {s['n_constraints']} constraints; "
              f"IPOPT {s['status']}, {iterations} iterations in all, max constraint "
              f"violation {s['max_constraint_violation']:.1e}; wall {wall:.1f} s "
              f"= {wall / tracking_wall:.2f}x the tracking solve")
        print(f"  vs the reference: coordinate RMSE <= {m['max_coordinate_rmse_deg']:.4f} deg "
              f"(max difference {np.degrees(diff[:, tm.rotational]).max():.4f} deg), "
              f"translations <= {100 * m['max_translation_rmse_m']:.4f} cm, final time "
              f"{result.final_time:.4f} s vs {reference.final_time:.4f} s "
              f"({100 * (result.final_time - reference.final_time) / reference.final_time:+.4f} %); "
              f"pelvis residuals <= {m['max_residual_force']:.1e} N / "
              f"{m['max_residual_moment']:.1e} N m")
        return m["max_coordinate_rmse_deg"] < 1.0 and abs(
            result.final_time - reference.final_time) < 0.01 * reference.final_time

    muscles, commands = ocp.sample_muscle_actuation(4)
    for label, extra in (("torque-driven", {}),
                         ("synergy-driven", dict(muscles=muscles, synergy_activations=commands))):
        r = ocp.track(tm, data, mesh_intervals=mesh, contact=cm, show_progress=False,
                      coordinate_error_deg=coordinate_error_deg, **extra)
        wall = r.solver["wall_time"]
        print(f"{label} tracking with modeled contact: IPOPT {r.solver['status']} in "
              f"{r.solver['iterations']} iterations, {wall:.1f} s; max coordinate RMSE vs "
              f"IK {r.metrics['max_coordinate_rmse_deg']:.2f} deg, final time "
              f"{r.final_time:.4f} s")
        ver = {"muscles": muscles} if extra else {}
        for guess, same_speed in ((1.05, True), (0.95, True), (1.05, False), (0.95, False)):
            name = (f"  {label} verification, final time guess {guess} x, "
                    + ("same mean speed" if same_speed else "no speed goal"))
            try:
                v = ocp.verify_with_contact(tm, data, r, cm, final_time_guess=guess,
                                             same_mean_speed=same_speed, max_iterations=300,
                                             show_progress=False, **ver)
            except SolverError as error:
                print(f"{name}: {error}")
                continue
            ok = report(name, v, r, wall)
            print("  attempts: " + "; ".join(
                ("two stages" if a["two_stage"] else "one stage") + (
                    f" cost {a['objective']:.2e}, T {a['final_time']:.4f} s, "
                    f"{a['iterations']} iterations, {a['wall_time']:.1f} s" if "objective" in a
                    else " did not converge") for a in v.solver["attempts"])
                + f" (cost of the tracking solution {v.solver['tracking_cost_bound']:.2e})")
            print(f"  acceptance (1 deg, 1 %): {'met' if ok else 'NOT met'}"
                  + (" (a local minimum)" if v.metrics["local_minimum"] else ""))
        if extra:
            continue
        ankle = r.actuated_names.index("ankle_angle_r")
        peak = r.torques[:, ankle].min()
        try:
            d = ocp.design(tm, data, r, contact=cm, show_progress=False, max_iterations=300,
                           torque_limits={"ankle_angle_r": (0.5 * peak, 1e4)})
        except SolverError as error:
            print(f"  design: {error}")
            continue
        report("  design, right plantarflexion capacity halved", d, r, wall)
        m = d.metrics
        print(f"  right ankle moment min {d.torques[:, ankle].min():.1f} N m (limit "
              f"{0.5 * peak:.1f}, reference {peak:.1f}); cycle time "
              f"{m['final_time_change_percent']:+.1f} %; ground reactions change "
              f"{m['ground_reaction_rmse_percent_bw']:.1f} % BW (RMSE vs reference)")


_TIMING = re.compile(r"^\s*([A-Za-z][A-Za-z0-9 ]*?)\.*:\s*([0-9.]+) \(sys:\s*([0-9.]+)\s+wall:"
                     r"\s*([0-9.]+)\)")


def ipopt_timing(text):
    """IPOPT's ``print_timing_statistics`` table: name -> (CPU seconds, wall seconds)."""
    out = {}
    for line in text.splitlines():
        match = _TIMING.match(line)
        if match:
            out[match.group(1).strip()] = (float(match.group(2)), float(match.group(4)))
    return out


def profiled_track(tm, data, solve=None, **kwargs):
    """``ocp.track`` (or ``solve``, e.g. ``ocp.design`` with its reference among
    ``kwargs``) with IPOPT's timing statistics; returns (result, profile dict).

    Split of the call's wall time: NLP build (CasADi functions and their derivatives),
    IPOPT's function and derivative evaluations (nmsm's CasADi code), the linear solver
    (IPOPT's primal-dual system solves: MUMPS factorizations and back solves), the rest of
    IPOPT, and what lies outside both (experimental targets, unpacking, metrics). IPOPT's
    parts also in CPU seconds of the main thread (``cpu``): on a loaded machine the wall
    times include waiting for a core."""
    import tempfile

    from nmsm import ocp
    from nmsm.console import console_to

    with tempfile.TemporaryDirectory() as folder:
        log = os.path.join(folder, "ipopt.txt")
        t0, c0 = time.perf_counter(), time.process_time()
        with console_to(log):
            r = (solve or ocp.track)(tm, data, show_progress=False, ipopt={
                "print_level": 3, "print_timing_statistics": "yes"}, **kwargs)
        total, cpu_total = time.perf_counter() - t0, time.process_time() - c0
        with open(log) as f:
            timing = ipopt_timing(f.read())
    zero = (0.0, 0.0)
    ipopt_cpu, ipopt_wall = timing.get("OverallAlgorithm", zero)
    eval_cpu, evaluation = timing.get("Function Evaluations", zero)
    lin_cpu, linear = timing.get("PDSystemSolverTotal", zero)
    evaluations = {k: timing.get(k, zero)[1] for k in (
        "Objective function", "Objective function gradient", "Equality constraints",
        "Inequality constraints", "Equality constraint Jacobian",
        "Inequality constraint Jacobian", "Lagrangian Hessian")}
    build = r.solver["build_time"]
    profile = dict(total=total, nlp_build=build, ipopt=ipopt_wall,
                   function_and_derivative_evaluation=evaluation, evaluations=evaluations,
                   linear_solver=linear,
                   mumps_symbolic_factorization=timing.get(
                       "LinearSystemSymbolicFactorization", zero)[1],
                   mumps_back_solve=timing.get("LinearSystemBackSolve", zero)[1],
                   ipopt_overhead=ipopt_wall - evaluation - linear,
                   outside_solver=total - build - ipopt_wall,
                   cpu=dict(process_total=cpu_total, ipopt=ipopt_cpu,
                            function_and_derivative_evaluation=eval_cpu,
                            linear_solver=lin_cpu,
                            ipopt_overhead=ipopt_cpu - eval_cpu - lin_cpu),
                   iterations=r.solver["iterations"], n_variables=r.solver["n_variables"],
                   n_constraints=r.solver["n_constraints"], status=r.solver["status"])
    return r, profile


def print_profile(label, p):
    print(f"{label}: {p['n_variables']} variables, {p['n_constraints']} constraints, "
          f"{p['iterations']} iterations ({p['status']}); {p['total']:.1f} s wall in all, "
          f"{p['cpu']['process_total']:.1f} s CPU (all threads)")
    c = p["cpu"]
    parts = (("NLP build (CasADi functions, exact derivatives)", p["nlp_build"], None),
             ("function + derivative evaluation", p["function_and_derivative_evaluation"],
              c["function_and_derivative_evaluation"]),
             ("linear solver (MUMPS factorization + solves)", p["linear_solver"],
              c["linear_solver"]),
             ("IPOPT overhead (rest of its algorithm)", p["ipopt_overhead"],
              c["ipopt_overhead"]),
             ("outside the solver (targets, unpacking, metrics)", p["outside_solver"], None))
    for name, seconds, cpu in parts:
        print(f"  {name:50s} {seconds:7.2f} s  {100 * seconds / p['total']:5.1f} %"
              + (f"   (CPU {cpu:.2f} s)" if cpu is not None else ""))
    top = sorted(p["evaluations"].items(), key=lambda kv: -kv[1])[:3]
    print("  largest evaluations: " + ", ".join(f"{k} {v:.2f} s" for k, v in top))


def profile(meshes=(70,), output=None):
    """Where the time of the synergy-driven full-body tracking goes (mesh 70: about the
    reference pipeline's 11k variables), next to the torque-driven tracking at the same
    mesh; written to ``output`` (default bench/measured/ocp_profile.json)."""
    import json
    from pathlib import Path

    from nmsm import ocp
    from nmsm.runtime import atomic_write

    model, data = ocp.load_sample_gait_data()
    tm = ocp.TorqueDrivenModel(model, data.load_bodies)
    t0 = time.perf_counter()
    muscles, commands = ocp.sample_muscle_actuation(4)
    fit = time.perf_counter() - t0
    print(f"surrogate of the 9 muscles (600 OpenSim poses): {fit:.1f} s")
    rows = []
    for N in meshes:
        for label, extra in (("torque-driven", {}),
                             ("synergy-driven", dict(muscles=muscles,
                                                     synergy_activations=commands))):
            _, p = profiled_track(tm, data, mesh_intervals=N, **extra)
            print_profile(f"{label} tracking, mesh {N}", p)
            rows.append(dict(problem=f"{label} tracking", mesh_intervals=N, **p))
    # a design case of the pelvic sarcoma study's kind (chapter 9): synergy-driven, mesh 20,
    # the study's design options, the hip flexor (iliacus) at half strength
    reference = ocp.track(tm, data, mesh_intervals=20, show_progress=False, muscles=muscles,
                          synergy_activations=commands)
    _, p = profiled_track(tm, data, solve=lambda m, d, **kw: ocp.design(m, d, reference, **kw),
                          muscles=muscles, strength={"iliacus_r": 0.5},
                          synergy_activation_error=0.05, control_error=5.0,
                          coordinate_error_deg=3.0)
    print_profile("synergy-driven design (iliacus at half strength), mesh 20", p)
    rows.append(dict(problem="synergy-driven design, iliacus at half strength",
                     mesh_intervals=20, **p))
    loop = _calibration_loop()
    print(f"calibration loop {loop:.2f} s")
    path = Path(output) if output else Path(__file__).resolve().parent / "measured" / \
        "ocp_profile.json"
    with atomic_write(path) as fh:
        json.dump(dict(calibration_loop_seconds=loop, surrogate_fit_seconds=fit, rows=rows,
                       command="python bench/ocp.py profile " + " ".join(map(str, meshes))),
                  fh, indent=1)
    print(f"written {path}")


def _calibration_loop():
    from nmsm.book import calibration_loop_seconds

    return calibration_loop_seconds()


if __name__ == "__main__":
    if sys.argv[1:2] == ["profile"]:
        profile([int(a) for a in sys.argv[2:]] or (70,))
    elif sys.argv[1:2] == ["contact-verification"]:
        from nmsm import ocp as _ocp

        _model, _data = _ocp.load_sample_gait_data()
        contact_verification_and_design(_ocp.TorqueDrivenModel(_model, _data.load_bodies),
                                        _data, *[int(a) for a in sys.argv[2:3]])
    else:
        main([int(a) for a in sys.argv[1:]] or (20, 50, 70))
