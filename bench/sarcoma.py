"""Benchmark of the pelvic sarcoma study (chapter 9): the cost of each post-surgery design
relative to the pre-surgery synergy-driven tracking of the same kind, measured in the same
run, with free (tracked) ground reactions and with modeled foot contact (the GCP spring
grids of both feet, quick stages); and the lower-back synergy estimate (right-leg MTP, left
leg, six synergies per side) relative to the free-reaction tracking; the pre-surgery
tracking with both legs and the lower back synergy-driven (:mod:`nmsm.sarcoma_actuation`,
modeled contact) relative to the right-leg modeled-contact tracking, with the calibration
loop's time of the same run beside it.

Run: ``python bench/sarcoma.py`` (about 15 minutes on 2 cores).
"""
import tempfile
import time

from nmsm import mtp, ocp, sarcoma, sarcoma_actuation, trunk_synergies
from nmsm.errors import SolverError
from nmsm.model import Model
from nmsm.muscle import MuscleParameters

DESIGN = dict(synergy_activation_error=0.05, control_error=5.0, coordinate_error_deg=3.0)


def calibration_loop():
    """Seconds of the calibration loop (``s += i * i`` for 10**7 i; 1 s fast, 4 s slow)."""
    t0 = time.perf_counter()
    exec("s = 0\nfor i in range(10**7): s += i * i")
    return time.perf_counter() - t0


def study(label, model, data, control, body_mass, contact=None):
    extra = {} if contact is None else dict(contact=contact, coordinate_error_deg=1.5)
    t0 = time.perf_counter()
    reference = ocp.track(model, data, mesh_intervals=20, show_progress=False,
                          muscles=control.muscles,
                          synergy_activations=control.synergy_activations, **extra)
    t_track = time.perf_counter() - t0
    print(f"{label}: pre-surgery tracking {t_track:.1f} s, "
          f"{reference.solver['iterations']} iterations")
    with tempfile.TemporaryDirectory() as folder:
        result = sarcoma.run_study(model, data, reference, control.muscles, body_mass,
                                   results_dir=folder, show_progress=False, contact=contact,
                                   **DESIGN)
        t0 = time.perf_counter()
        sarcoma.run_study(model, data, reference, control.muscles, body_mass,
                          results_dir=folder, show_progress=False, contact=contact, **DESIGN)
        t_resume = time.perf_counter() - t0
    for s, seconds in result.seconds.items():
        p = result.cases[s]
        print(f"  psoas {100 * s:3.0f} %: design + outcomes {seconds:.1f} s = "
              f"{seconds / t_track:.2f} x tracking, {p.solver['iterations']} iterations, "
              f"{p.solver['status']}, final time {p.metrics['final_time_change_percent']:+.2f} %")
    print(f"  resume with every case finished: {t_resume:.2f} s = "
          f"{t_resume / t_track:.3f} x tracking")
    print("  not converged:", result.failed or "none")
    return t_track


def main():
    t0 = time.perf_counter()
    control = sarcoma.whole_leg_actuation()
    t_setup = time.perf_counter() - t0
    model_path, data = ocp.load_sample_gait_data()
    model = ocp.TorqueDrivenModel(model_path, data.load_bodies)
    body_mass = Model.load(model_path).mass
    t_free = study("free ground reactions", model, data, control, body_mass)
    print(f"surrogate + whole-leg MTP + NMF: {t_setup:.1f} s ({t_setup / t_free:.1f} x "
          "free-reaction tracking)")
    t0 = time.perf_counter()
    trunk, left, mtp_result = trunk_synergies.sample_trunk_synergies()
    t_trunk = time.perf_counter() - t0
    print(f"whole-leg MTP + left leg + lower-back synergies ({trunk.n_synergies} per side, "
          f"{trunk.info['restarts']} starts): {t_trunk:.1f} s ({t_trunk / t_free:.1f} x "
          f"free-reaction tracking), of which the synergy starts {trunk.seconds:.1f} s; "
          f"largest moment RMSE {max(trunk.rmse.values()):.2f} N m")
    t0 = time.perf_counter()
    contact = ocp.ContactModel(model, ocp.sample_foot_contact(quick=True))
    t_gcp = time.perf_counter() - t0
    print(f"GCP of both feet (quick) + contact model: {t_gcp:.1f} s ({t_gcp / t_free:.1f} x "
          "free-reaction tracking)")
    t_contact = study("modeled contact", model, data, control, body_mass, contact)
    print(f"modeled-contact tracking = {t_contact / t_free:.2f} x the free-reaction tracking")
    t0 = time.perf_counter()
    right = MuscleParameters.from_osim(model_path,
                                       list(mtp.read_osim_groups(model_path)["right_leg"]))
    # the synergies of sample_full_body_control: activations <= 1, the tracking model's
    # moments (the same MTP and left leg as above)
    bounded, _, _ = trunk_synergies.sample_trunk_synergies(
        chain=(left, mtp_result, right), max_activation=1.0,
        joint_moments=sarcoma_actuation.tracking_model_moments(model, data))
    full = sarcoma_actuation.full_body_control(bounded, mtp_result, right)
    t_build = time.perf_counter() - t0
    t0 = time.perf_counter()
    try:
        _, report = sarcoma_actuation.pre_surgery_tracking(full, model, data, contact)
    except SolverError as exc:
        print(f"both legs + lower back synergy-driven tracking did not converge after "
              f"{time.perf_counter() - t0:.1f} s ({exc}); calibration loop "
              f"{calibration_loop():.2f} s")
        return
    loop = calibration_loop()
    print(f"both legs + lower back synergy-driven ({full.info['n_muscles']} muscles, "
          f"{full.info['n_synergies']} synergies, mesh {sarcoma_actuation.SAMPLE_MESH_INTERVALS}),"
          f" modeled contact: synergies (bounded) + surrogates + actuation {t_build:.1f} s; "
          f"tracking "
          f"{report['seconds']:.1f} s = {report['seconds'] / t_contact:.2f} x the right-leg "
          f"modeled-contact tracking, {report['iterations']} iterations, {report['status']}, "
          f"max residual {max(report['max_residual_force'], report['max_residual_moment']):.1e},"
          f" max coordinate RMSE {report['max_coordinate_rmse_deg']:.2f} deg; calibration "
          f"loop {loop:.2f} s")


if __name__ == "__main__":
    main()
