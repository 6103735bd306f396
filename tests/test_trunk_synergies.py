"""Lower-back activations estimated jointly with per-side synergies (nmsm.trunk_synergies):
synthetic sides built from known synergies that must be recovered, and the analytic
minimum-effort split between two redundant muscles."""
import numpy as np
import pandas as pd
import pytest

from nmsm import trunk_synergies as ts
from nmsm.errors import DataError, ModelError, SettingsError
from nmsm.muscle import MuscleParameters, muscle_tendon_force
from nmsm.ncp import CostTerms, bspline_basis, match_synergies
from nmsm.ncp_data import NCPData

N = 61
TIME = np.linspace(0.0, 1.1, N)
COORDINATES = ["hip_r", "knee_r", "hip_l", "knee_l", "lumbar_extension", "lumbar_bending"]


def _side(rng, suffix, k):
    """Known synergies of one side: 6 leg muscles, 2 lower-back muscles; activations
    basis @ nodes @ weights (exactly in the estimate's B-spline space)."""
    legs = [f"leg{i}{suffix}" for i in range(6)]
    back = [f"back{i}{suffix}" for i in range(2)]
    # sparse synergy vectors (each muscle left out of some synergy): a unique factorization
    weights = rng.uniform(0.2, 1.0, (k, 8)) * (rng.uniform(0, 1, (k, 8)) > 0.4)
    weights[np.arange(k), np.arange(k)] = 1.0
    weights /= weights.sum(axis=1, keepdims=True)
    nodes = rng.uniform(0.0, 1.0, (21, k)) ** 3 * 2.0
    return legs, back, weights, bspline_basis(N, 21) @ nodes


def _synthetic(k=3, seed=11):
    rng = np.random.default_rng(seed)
    sides = [_side(rng, s, k) for s in ("_r", "_l")]
    muscles, activations = [], []
    for legs, back, weights, synergy in sides:
        muscles += legs + back
        activations.append(synergy @ weights)
    a = np.hstack(activations)
    assert 0.01 < a.max() < 0.9
    m = len(muscles)
    params = MuscleParameters(muscles, rng.uniform(1000, 2500, m), rng.uniform(0.08, 0.12, m),
                              rng.uniform(0.1, 0.25, m), np.zeros(m))
    phase = 2 * np.pi * TIME[:, None] / TIME[-1]
    lmt = (params.optimal_fiber_length + params.tendon_slack_length) * (
        1 + 0.02 * np.sin(phase + rng.uniform(0, 6, m)))
    arms = np.zeros((N, m, len(COORDINATES)))
    for s, (legs, back, _, _) in enumerate(sides):
        rows = [muscles.index(n) for n in legs]
        arms[:, rows, 2 * s:2 * s + 2] = rng.uniform(-0.05, 0.05, (6, 2))[None]
        rows = [muscles.index(n) for n in back]
        # an extensor and a flexor per side, both bending towards their side
        sign = 1.0 if s == 0 else -1.0
        arms[:, rows, 4] = [0.05, -0.04]
        arms[:, rows, 5] = [sign * 0.03, sign * 0.05]
    arms += 0.005 * np.sin(phase[:, :, None] + rng.uniform(0, 6, arms.shape[1:]))
    vmt = np.gradient(lmt, TIME, axis=0)
    moments = np.einsum("nm,nmc->nc", muscle_tendon_force(a, lmt, vmt, params), arms)
    tracked = [n for n in muscles if n.startswith("leg")]
    table = pd.DataFrame(a, index=TIME, columns=muscles)[tracked]
    data = NCPData(TIME, muscles, COORDINATES, lmt, vmt, arms, moments, params, table)
    return data, a, sides


# moment tracking tight, the lower-back minimization too weak to bias the recovery
RECOVERY = dict(moment_allowable_error=0.5, activation_allowable_error=0.05,
                minimization_allowable_value=20.0)


def test_known_synergies_are_recovered_and_fewer_fit_worse(tmp_path):
    data, truth, sides = _synthetic(k=3)
    est = ts.estimate_trunk_synergies(data, 3, RECOVERY, restarts=2, seed=1)
    assert est.info["converged_starts"] >= 1
    assert est.vaf["RightLeg"] > 0.999 and est.vaf["LeftLeg"] > 0.999
    assert max(est.rmse.values()) < 0.1                  # N m, moments of 20-100 N m
    assert min(est.r_squared.values()) > 0.9999
    # the lower back, which has no data, is found from the lumbar moments
    back = [data.muscles.index(n) for n in data.muscles if n.startswith("back")]
    np.testing.assert_allclose(est.activations.to_numpy()[:, back], truth[:, back], atol=0.01)
    # the synergy vectors themselves (cosine similarity after matching)
    for side, (legs, back_names, weights, _) in zip(("RightLeg", "LeftLeg"), sides):
        got = est.synergies.weights_of(side)[legs + back_names].to_numpy()
        order, similarity = match_synergies(weights, got)
        assert np.min(similarity) > 0.99, side
    # starting from the tracked activations alone (lower back 0) the lumbar is not fitted
    assert est.initial_rmse["lumbar_extension"] > 100 * est.rmse["lumbar_extension"]
    # two synergies per side cannot: worse VAF and moments
    fewer = ts.estimate_trunk_synergies(data, 2, RECOVERY, restarts=2, seed=1)
    assert max(fewer.vaf.values()) < min(est.vaf.values()) - 0.005
    assert max(fewer.rmse.values()) > 10 * max(est.rmse.values())
    # saved and loaded back
    est.save(tmp_path / "trunk")
    back_result = ts.TrunkSynergyResult.load(tmp_path / "trunk")
    assert back_result.rmse == est.rmse and back_result.vaf == est.vaf
    assert back_result.n_synergies == 3
    np.testing.assert_allclose(back_result.activations.to_numpy(), est.activations.to_numpy(),
                               atol=1e-9)
    assert list(back_result.fit_table().index) == COORDINATES
    with pytest.raises(DataError, match="result.json"):
        ts.TrunkSynergyResult.load(tmp_path)


def test_the_problem_is_ncps_synergy_optimization():
    """The matrix-product problem and NCP's (:func:`nmsm.ncp.optimize_synergies`, a scalar
    graph of the same cost) from the same NMF start reach the same optimum."""
    from nmsm.ncp import optimize_synergies

    data, _, _ = _synthetic(k=2, seed=4)
    est = ts.estimate_trunk_synergies(data, 2, RECOVERY, restarts=1, seed=2)
    ncp = optimize_synergies(data, 2, costs=CostTerms(**RECOVERY), restarts=1, seed=2)
    assert est.info["cost"] == pytest.approx(ncp.metrics["cost"], rel=1e-6)
    for term, value in ncp.metrics["cost_terms"].items():
        assert est.info["cost_terms"][term] == pytest.approx(value, rel=1e-5), term
    np.testing.assert_allclose(est.activations.to_numpy(), ncp.activations.to_numpy(),
                               atol=1e-5)
    np.testing.assert_allclose(est.synergies.model_moments.to_numpy(),
                               ncp.model_moments.to_numpy(), atol=1e-4)


def test_redundant_muscles_share_the_moment_with_least_effort():
    """Two lower-back muscles at optimal length, one with twice the moment arm: minimizing
    the mean squared activation beside the moment error gives, frame by frame,
    a_i = 2 kappa c_i M' / (1 + 2 kappa sum c^2) with c_i the active moment of muscle i at
    full activation, M' the moment less the passive one and kappa = (a* / M*)^2."""
    names = ["strong_r", "weak_r"]
    params = MuscleParameters(names, [1000.0, 1000.0], [0.1, 0.1], [0.2, 0.2], [0.0, 0.0])
    lmt = np.full((N, 2), 0.3)
    vmt = np.zeros((N, 2))
    arms = np.zeros((N, 2, 1))
    arms[:, :, 0] = [0.04, 0.02]
    passive = muscle_tendon_force(np.zeros((N, 2)), lmt, vmt, params)
    c = (muscle_tendon_force(np.ones((N, 2)), lmt, vmt, params) - passive)[0] * [0.04, 0.02]
    nodes = np.abs(np.sin(np.linspace(0, 3, 21))) * 30.0 + 2.0
    target = bspline_basis(N, 21) @ nodes                 # N m beyond the passive moment
    moments = (target + (passive * arms[:, :, 0]).sum(axis=1))[:, None]
    data = NCPData(TIME, names, ["lumbar_extension"], lmt, vmt, arms, moments, params,
                   pd.DataFrame(index=TIME))
    allowable, effort = 1.0, 0.1
    est = ts.estimate_trunk_synergies(data, 1, CostTerms(
        moment_allowable_error=allowable, minimization_allowable_value=effort), restarts=2)
    kappa = (effort / allowable) ** 2
    expected = 2 * kappa * c[None, :] * target[:, None] / (1 + 2 * kappa * np.sum(c**2))
    got = est.activations.to_numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(got[:, 0] / got[:, 1], 2.0, rtol=1e-5)
    assert set(est.lower_back) == set(names) and est.vaf == {}


def test_muscles_without_a_side_and_mismatched_parameters_are_refused():
    data, _, _ = _synthetic(k=2)
    names = [n.replace("back0_r", "back0") for n in data.muscles]
    params = MuscleParameters(names, data.parameters.max_isometric_force,
                              data.parameters.optimal_fiber_length,
                              data.parameters.tendon_slack_length,
                              data.parameters.pennation_angle_at_optimal)
    odd = NCPData(TIME, names, COORDINATES, data.muscle_tendon_lengths,
                  data.muscle_tendon_velocities, data.moment_arms,
                  data.inverse_dynamics_moments, params, data.activations)
    with pytest.raises(SettingsError, match="without a side suffix.*back0"):
        ts.estimate_trunk_synergies(odd, 2)
    a = MuscleParameters(["x_r"], [100.0], [0.1], [0.2], [0.0])
    both = ts.combine_parameters(a, MuscleParameters(["y_l"], [50.0], [0.1], [0.3], [0.1]))
    assert both.names == ["x_r", "y_l"]
    np.testing.assert_array_equal(both.tendon_slack_length, [0.2, 0.3])
    np.testing.assert_array_equal(both.pennation_angle_at_optimal, [0.0, 0.1])
    with pytest.raises(ModelError, match="repeat"):
        ts.combine_parameters(a, a)


def test_activation_bound_holds_at_every_frame_and_is_active():
    data, truth, _ = _synthetic(k=3)
    bound = 0.7 * truth.max()          # the known synergies exceed it: the bound must bite
    est = ts.estimate_trunk_synergies(data, 3, RECOVERY, restarts=1, seed=1,
                                      max_activation=bound)
    a = est.activations.to_numpy()
    assert a.max() <= bound + 1e-6
    assert a.max() > bound - 1e-3            # active: the fit needs more than the bound
    assert est.info["max_activation"] == pytest.approx(bound)
    # the moments it cannot reach are worse than without the bound, but still close
    free = ts.estimate_trunk_synergies(data, 3, RECOVERY, restarts=1, seed=1)
    assert free.activations.to_numpy().max() > bound + 0.01
    assert max(est.rmse.values()) > max(free.rmse.values())
    with pytest.raises(SettingsError, match="max_activation must be positive"):
        ts.estimate_trunk_synergies(data, 3, RECOVERY, restarts=1, max_activation=0.0)
