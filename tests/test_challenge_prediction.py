"""The official predictor's inputs: a submission's profiles (0 % = the paretic heel strike)
handed to the design problem (0 = the reference's start) agree with the scorer's own
profiles at every phase; the heel strike of a cycle is found where the vertical force
crosses the threshold (analytical); a prediction that does not converge scores nothing and
says so. The default predictor of the commands is the official one."""
from types import SimpleNamespace

import numpy as np
import pytest

from nmsm.challenge import AFO, Exoskeleton, FESChannel
from nmsm.challenge import intervention as I
from nmsm.challenge import prediction as P
from nmsm.challenge.predictor import DEFAULT_PREDICTOR, load_predictor
from nmsm.errors import SolverError
from nmsm.ocp.interventions import periodic_profile, stimulation_excitation

MASS, SHIFT = 70.0, 0.07
INTERVENTION = {
    "exoskeleton": {"torque_per_kg": [0.0, 0.2, 0.1, -0.05]},
    "afo": {"stiffness_per_kg": 2.0, "neutral_angle": 5.0},
    "fes": [{"muscle": "soleus_r", "amplitude": 0.2, "windows": [[20.0, 50.0], [90.0, 100.0]]},
            {"muscle": "tibant_r", "amplitude": 0.1, "windows": [[60.0, 95.0]]}],
    "strength_training": {"soleus_r": 0.2}}


def _setup():
    subject = SimpleNamespace(weakness={"soleus_r": 0.5, "gasmed_r": 0.5})
    return P.Setup(subject, None, None, None, None, MASS, SHIFT)


def test_design_inputs_follow_the_submission_from_the_paretic_heel_strike():
    kw = P.design_inputs(_setup(), INTERVENTION)
    phase = (np.arange(400) + 0.5) / 400     # the design's phase (0 = its start), off the edges
    challenge_phase = phase - SHIFT
    exo = Exoskeleton((0.0, 0.2, 0.1, -0.05))
    knots = kw["exoskeleton_torque"][P.ANKLE]
    assert len(knots) == P.EXO_KNOTS
    at_knots = np.arange(P.EXO_KNOTS) / P.EXO_KNOTS
    np.testing.assert_allclose(periodic_profile(knots, at_knots),
                               I.exoskeleton_ankle_moment(exo, at_knots - SHIFT, MASS),
                               atol=1e-12)
    # between the knots the resampled profile is within the profile's change over a knot
    step = np.abs(np.diff(np.r_[exo.torque_per_kg, exo.torque_per_kg[0]])).max() * 4 * MASS
    assert np.abs(periodic_profile(knots, phase) - I.exoskeleton_ankle_moment(
        exo, challenge_phase, MASS)).max() <= step / P.EXO_KNOTS + 1e-12
    k, q0 = kw["orthosis"][P.ANKLE]
    q = np.deg2rad([0.0, 5.0, 12.0])
    np.testing.assert_allclose(-k * (q - q0), I.afo_moment(AFO(2.0, 5.0), q, MASS), atol=1e-12)
    names = ["tibant_r", "gasmed_r", "soleus_r"]
    channels = (FESChannel("soleus_r", 0.2, ((20.0, 50.0), (90.0, 100.0))),
                FESChannel("tibant_r", 0.1, ((60.0, 95.0),)))
    np.testing.assert_allclose(stimulation_excitation(kw["stimulation"], phase, names),
                               I.fes_excitation(channels, challenge_phase, names), atol=1e-12)
    assert kw["strength"] == {"soleus_r": pytest.approx(1.2)}   # on top of the weakness
    assert P.design_inputs(_setup(), None) == {}


def test_heel_strike_phase_interpolates_the_threshold_crossing():
    t = np.linspace(0.0, 1.0, 11)
    fy = np.array([0, 0, 0, 10, 30, 500, 600, 40, 0, 0, 0], float)
    G = np.zeros((11, 12))
    G[:, 6 + 1] = fy
    result = SimpleNamespace(load_bodies=["calcn_l", "calcn_r"], ground_reactions=G, time=t)
    # 20 N between 10 N at 0.3 and 30 N at 0.4: phase 0.35
    assert P.heel_strike_phase(result, "r", 20.0) == pytest.approx(0.35)
    with pytest.raises(Exception, match="no heel strike of calcn_l"):
        P.heel_strike_phase(result, "l", 20.0)


def test_a_prediction_that_does_not_converge_scores_nothing(monkeypatch, tmp_path):
    monkeypatch.setattr(P, "prediction_setup", lambda subject=None, cache_folder=None: _setup())

    def fail(setup, intervention=None, results_dir=None):
        raise SolverError("IPOPT Maximum_Iterations_Exceeded")

    monkeypatch.setattr(P, "predict_gait", fail)
    out = P.predict(tmp_path, None)
    assert out == {"converged": False, "message": "the prediction did not converge: IPOPT "
                                                  "Maximum_Iterations_Exceeded"}


def test_the_default_predictor_is_the_official_one():
    assert DEFAULT_PREDICTOR == "nmsm.challenge.prediction:predict"
    assert load_predictor(DEFAULT_PREDICTOR) is P.predict
