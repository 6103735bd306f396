"""Robustness of the torque-driven verification of the sample gait cycle: the same
verification from several starts, iterations and status of both stages, and how far each
result is from the tracking solution.

Run: python bench/verification_starts.py [mesh_intervals]   (default 20, the test's mesh).
Starts: final_time_guess 0.95, 1.0, 1.02, 1.05, 1.1 (the stage-1 start is the experimental
motion at that cycle time). Every start should converge (cap 150 iterations, as in the test)
to the same solution; a start that does not is printed with its status.
"""
from __future__ import annotations

import sys
import time


def main(mesh=20, guesses=(0.95, 1.0, 1.02, 1.05, 1.1)):
    import numpy as np

    from nmsm import ocp
    from nmsm.errors import SolverError

    model_path, data = ocp.load_sample_gait_data()
    model = ocp.TorqueDrivenModel(model_path, data.load_bodies)
    tracking = ocp.track(model, data, mesh_intervals=mesh, show_progress=False)
    print(f"tracking: {mesh} intervals, {tracking.solver['iterations']} iterations")
    print(f"{'final_time_guess':>16s} {'stage 1':>8s} {'stage 2':>8s} {'final time error %':>19s} "
          f"{'max angle diff deg':>19s} {'s':>6s}")
    for guess in guesses:
        t0 = time.perf_counter()
        try:
            v = ocp.verify(model, data, tracking, final_time_guess=guess, max_iterations=150,
                           show_progress=False)
        except SolverError as exc:
            print(f"{guess:16.2f}  not converged: {exc}")
            continue
        diff = np.degrees(np.abs(v.coordinates - tracking.coordinates)[:, model.rotational]).max()
        print(f"{guess:16.2f} {v.solver['stage_1']['iterations']:8d} {v.solver['iterations']:8d} "
              f"{v.metrics['final_time_error_percent']:19.1e} {diff:19.1e} "
              f"{time.perf_counter() - t0:6.1f}")


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:]))
