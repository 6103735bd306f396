"""Benchmark of the pelvic sarcoma study (chapter 9): the cost of each post-surgery design
relative to the pre-surgery synergy-driven tracking of the same kind, measured in the same
run, with free (tracked) ground reactions and with modeled foot contact (the GCP spring
grids of both feet, quick stages); and the lower-back synergy estimate (right-leg MTP, left
leg, six synergies per side) relative to the free-reaction tracking.

Run: ``python bench/sarcoma.py`` (about 5 minutes on 2 cores).
"""
import tempfile
import time

from nmsm import ocp, sarcoma, trunk_synergies
from nmsm.model import Model

DESIGN = dict(synergy_activation_error=0.05, control_error=5.0, coordinate_error_deg=3.0)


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
    trunk, _, _ = trunk_synergies.sample_trunk_synergies()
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


if __name__ == "__main__":
    main()
