"""A small sweep set-up for tests/test_sarcoma_sweep.py (a module of its own so each sweep
task imports only it): the planar knee with the study's muscles (tests/test_sarcoma.py),
the pre-surgery tracking at 6 mesh intervals, outcomes without feet."""
from nmsm import ocp
from nmsm.cache import cached
from nmsm.sarcoma import PSOAS
from nmsm.sarcoma_sweep import SweepSetup

from test_ocp import PLANAR, synthetic_cycle
from test_sarcoma import knee_actuation


def outcomes(result, muscles, body_mass):
    """Final time (s) and RMS knee angle (rad): the planar model has no feet."""
    if muscles.strength.get(PSOAS) == 0.25:
        raise RuntimeError("outcomes failed at 25 %")      # one failing case
    return dict(final_time=float(result.final_time), knee_rms=float(
        (result.coordinates[:, 3] ** 2).mean() ** 0.5), model="planar knee")


def planar_setup(cache_folder=None, mesh_intervals=6) -> SweepSetup:
    data, _ = synthetic_cycle(n=21)
    act, _ = knee_actuation()
    reference = cached("toy_sarcoma_reference", {"mesh_intervals": mesh_intervals},
                       lambda: ocp.track(PLANAR, data, mesh_intervals=mesh_intervals,
                                         contact_threshold=1.0, muscles=act,
                                         show_progress=False), folder=cache_folder)
    return SweepSetup(PLANAR, data, reference, act, 70.0, {}, outcome_function=outcomes)
