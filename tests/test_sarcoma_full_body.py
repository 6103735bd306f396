"""nmsm.sarcoma_actuation: both legs and the lower back synergy-driven.

Oracles: per-group actuations built independently (their muscle moments, summed per
coordinate, must equal the combined actuation's) and the numpy rigid-tendon model of
:mod:`nmsm.muscle` on each group surrogate's own numpy geometry; synergy activations
constructed to produce the synthetic planar cycle's knee moment exactly, which the
synergy-driven tracking must recover.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from nmsm import muscle, ocp, sarcoma_actuation as sa
from nmsm.errors import DataError, ModelError
from nmsm.surrogate import MuscleSurrogate

from test_ocp import PLANAR, SYNERGY_WEIGHTS, synthetic_cycle, three_muscles

GROUPS = {"right_leg": (["glmax1_r", "recfem_r", "soleus_r"],
                        [["hip_flexion_r", "hip_adduction_r", "hip_rotation_r"],
                         ["hip_flexion_r", "hip_adduction_r", "hip_rotation_r", "knee_angle_r"],
                         ["ankle_angle_r", "subtalar_angle_r"]]),
          "left_leg": (["glmax1_l", "recfem_l", "soleus_l"],
                       [["hip_flexion_l", "hip_adduction_l", "hip_rotation_l"],
                        ["hip_flexion_l", "hip_adduction_l", "hip_rotation_l", "knee_angle_l"],
                        ["ankle_angle_l", "subtalar_angle_l"]]),
          "lower_back": (["ercspn_r", "extobl_r", "ercspn_l", "extobl_l"],
                         [list(sa.LUMBAR_COORDINATES)] * 4)}
SIDES = {"RightLeg": ["glmax1_r", "recfem_r", "soleus_r", "ercspn_r", "extobl_r"],
         "LeftLeg": ["glmax1_l", "recfem_l", "soleus_l", "ercspn_l", "extobl_l"]}


def group_surrogate(names, spans, coordinates, rng):
    """Quadratic lengths in each muscle's spanned coordinates, random coefficients (moment
    arms of centimetres), random centre and scale per coordinate."""
    exps, coefs = [], []
    for span in spans:
        k = len(span)
        e = [np.zeros(k, int)] + list(np.eye(k, dtype=int)) + \
            [np.eye(k, dtype=int)[i] + np.eye(k, dtype=int)[j]
             for i in range(k) for j in range(i, k)]
        exps.append(np.array(e))
        coefs.append(np.r_[0.25, rng.uniform(-0.03, 0.03, len(e) - 1)])
    center = rng.uniform(-0.2, 0.2, len(coordinates))
    scale = rng.uniform(0.4, 0.9, len(coordinates))
    info = {"_sampling": {"low": list(center - scale), "high": list(center + scale)}}
    return MuscleSurrogate(list(names), list(coordinates), spans, exps, coefs, center, scale,
                           info)


def synthetic_parts(seed=0):
    rng = np.random.default_rng(seed)
    surrogates = {g: group_surrogate(names, spans, sa.GROUP_COORDINATES[g], rng)
                  for g, (names, spans) in GROUPS.items()}
    names = [m for g in GROUPS for m in GROUPS[g][0]]
    n = len(names)
    parameters = muscle.MuscleParameters(names, rng.uniform(300, 1500, n),
                                         rng.uniform(0.05, 0.12, n), rng.uniform(0.15, 0.25, n),
                                         np.zeros(n))
    rows, labels = [], []
    for side, members in SIDES.items():
        for p in range(2):
            row = pd.Series(0.0, index=names)
            row[members] = rng.uniform(0.1, 1.0, len(members))
            rows.append(row / row.sum())
            labels.append(f"{side}_{p + 1}")
    weights = pd.DataFrame(rows, index=labels)
    return surrogates, parameters, weights


@pytest.fixture(scope="module")
def full_body_model():
    from nmsm.trunk_muscles import sample_model

    return ocp.TorqueDrivenModel(sample_model(), ["calcn_r", "calcn_l"])


def test_combined_moments_are_the_sum_of_the_groups(full_body_model):
    tm = full_body_model
    surrogates, parameters, weights = synthetic_parts()
    act = sa.full_body_actuation(surrogates, parameters, weights, SIDES)
    assert act.coordinates == list(sa.FULL_BODY_COORDINATES)
    assert act.muscle_names == [m for g in GROUPS for m in GROUPS[g][0]]
    assert act.surrogate.fit_info["_groups"] == {g: v[0] for g, v in GROUPS.items()}
    # the block-diagonal structure: side r's synergies never touch a left muscle
    W = act.synergy_weights
    for r, label in enumerate(weights.index):
        side = label.rsplit("_", 1)[0]
        other = [act.muscle_names.index(m) for s, ms in SIDES.items() if s != side for m in ms]
        assert np.all(W[r, other] == 0) and W[r].sum() == pytest.approx(1.0)
    rng = np.random.default_rng(5)
    n = 7
    q = rng.uniform(-0.4, 0.4, (n, len(tm.free)))
    u = rng.uniform(-2.0, 2.0, (n, len(tm.free)))
    c = rng.uniform(0.0, 0.5, (n, act.n_synergies))
    moments, activations = act.evaluate(tm, q, u, c)
    np.testing.assert_allclose(activations, c @ W, atol=1e-12)
    total = np.zeros_like(moments)
    oracle = np.zeros_like(moments)
    for g, s in surrogates.items():
        cols = [act.muscle_names.index(m) for m in s.muscle_names]
        coords = list(s.coordinate_names)
        part = ocp.MuscleActuation(coords, s, parameters.subset(list(s.muscle_names)),
                                   W[:, cols])
        m_g, a_g = part.evaluate(tm, q, u, c)
        np.testing.assert_allclose(a_g, activations[:, cols], atol=1e-12)
        rows = [act.coordinates.index(x) for x in coords]
        total[:, rows] += m_g
        # numpy geometry and rigid-tendon forces of the group on its own
        qi = q[:, [tm.index[x] for x in coords]]
        ui = u[:, [tm.index[x] for x in coords]]
        lengths, arms, velocities = s.geometry(qi, ui)
        forces = muscle.muscle_tendon_force(c @ W[:, cols], lengths, velocities,
                                            parameters.subset(list(s.muscle_names)))
        oracle[:, rows] += np.einsum("nmc,nm->nc", arms, forces)
    assert np.abs(moments).max() > 10.0          # the moments are not trivially zero
    np.testing.assert_allclose(moments, total, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(moments, oracle, rtol=1e-9, atol=1e-9)
    # the combined geometry is each group's, muscle by muscle
    combined = act.surrogate
    qc = q[:, [tm.index[x] for x in combined.coordinate_names]]
    for g, s in surrogates.items():
        cols = [combined.muscle_names.index(m) for m in s.muscle_names]
        qi = q[:, [tm.index[x] for x in s.coordinate_names]]
        np.testing.assert_allclose(combined.lengths(qc)[:, cols], s.lengths(qi), atol=1e-12)
        arms = combined.moment_arms(qc)[:, cols][:, :, [combined.coordinate_names.index(x)
                                                         for x in s.coordinate_names]]
        np.testing.assert_allclose(arms, s.moment_arms(qi), atol=1e-12)
    # the sampled box carries over per coordinate (bounds of the tracking)
    box = combined.fit_info["_sampling"]
    for g, s in surrogates.items():
        for i, x in enumerate(s.coordinate_names):
            k = combined.coordinate_names.index(x)
            assert box["low"][k] == s.fit_info["_sampling"]["low"][i]
            assert box["high"][k] == s.fit_info["_sampling"]["high"][i]


def test_bad_weights_and_mismatched_groups_are_reported():
    surrogates, parameters, weights = synthetic_parts()
    # a weight column for a muscle the actuation does not have
    bad = weights.assign(psoas_r=0.0)
    with pytest.raises(DataError, match="psoas_r not in the actuation"):
        sa.full_body_actuation(surrogates, parameters, bad, SIDES)
    # a muscle without weights
    with pytest.raises(DataError, match="no synergy weights for muscle.*soleus_l"):
        sa.full_body_actuation(surrogates, parameters, weights.drop(columns="soleus_l"), SIDES)
    # a right-side synergy acting on a left muscle: not block-diagonal
    leak = weights.copy()
    leak.loc["RightLeg_2", "ercspn_l"] = 0.1
    with pytest.raises(DataError, match="'RightLeg_2' of side RightLeg .* ercspn_l"):
        sa.full_body_actuation(surrogates, parameters, leak, SIDES)
    negative = weights.copy()
    negative.loc["LeftLeg_1", "recfem_l"] = -0.1
    with pytest.raises(DataError, match="'LeftLeg_1' on muscle 'recfem_l'"):
        sa.full_body_actuation(surrogates, parameters, negative, SIDES)
    with pytest.raises(DataError, match="is of no side"):
        sa.full_body_actuation(surrogates, parameters, weights.rename(
            index={"LeftLeg_1": "Trunk_1"}), SIDES)
    with pytest.raises(DataError, match="belong to no side"):
        sa.full_body_actuation(surrogates, parameters, weights,
                               {"RightLeg": SIDES["RightLeg"], "LeftLeg": SIDES["LeftLeg"][1:]})
    # a coordinate shared by two groups with different normalizations
    right = surrogates["right_leg"]
    shifted = MuscleSurrogate(["vaslat_r"], ["knee_angle_r"], [["knee_angle_r"]],
                              [np.array([[0], [1]])], [np.array([0.3, 0.01])],
                              np.array([right.center[3] + 0.1]), np.array([right.scale[3]]))
    with pytest.raises(ModelError, match="'knee_angle_r' has centre/scale .* group 'extra'"):
        sa.combine_surrogates({**surrogates, "extra": shifted})
    # a muscle in two groups
    with pytest.raises(ModelError, match="glmax1_r, recfem_r, soleus_r of group 'again'"):
        sa.combine_surrogates({**surrogates, "again": right})
    # muscle-driven coordinates no muscle spans
    with pytest.raises(ModelError, match="elbow_flex_r are spanned by no muscle"):
        sa.full_body_actuation(surrogates, parameters, weights, SIDES,
                               coordinates=list(sa.FULL_BODY_COORDINATES) + ["elbow_flex_r"])
    # parameters lacking a muscle
    with pytest.raises(DataError, match="no muscle parameters for extobl_l"):
        sa.full_body_actuation(surrogates, parameters.subset(parameters.names[:-1]), weights,
                               SIDES)


def planar_two_sides():
    """The planar knee driven by two 'sides' of three muscles each (the test_ocp muscles and
    a weaker copy), each side with its two synergies: a block-diagonal (4, 6) weight
    matrix over two surrogate groups sharing the knee."""
    right = three_muscles()
    left = three_muscles(max_isometric_force=(200.0, 300.0, 150.0))
    def renamed(act, suffix):
        s = act.surrogate
        names = [f"{m}_{suffix}" for m in s.muscle_names]
        return MuscleSurrogate(names, s.coordinate_names, s.spanned_coordinates, s.exponents,
                               s.coefficients, s.center, s.scale,
                               {"_sampling": {"low": [-0.6 - 0.5], "high": [-0.6 + 0.5]}})
    surrogates = {"right": renamed(right, "r"), "left": renamed(left, "l")}
    p_r, p_l = right.parameters, left.parameters
    names = surrogates["right"].muscle_names + surrogates["left"].muscle_names
    parameters = muscle.MuscleParameters(
        names, **{k: np.r_[getattr(p_r, k), getattr(p_l, k)]
                  for k in muscle.MuscleParameters._ARRAYS})
    W = np.zeros((4, 6))
    W[:2, :3], W[2:, 3:] = SYNERGY_WEIGHTS, SYNERGY_WEIGHTS
    weights = pd.DataFrame(W, index=["r_1", "r_2", "l_1", "l_2"], columns=names)
    sides = {"r": names[:3], "l": names[3:]}
    return sa.full_body_actuation(surrogates, parameters, weights, sides)


def test_two_sided_synergy_tracking_recovers_known_synergy_activations():
    data, (q, u, a) = synthetic_cycle()
    act = planar_two_sides()
    tm = ocp.TorqueDrivenModel(PLANAR, data.load_bodies)
    tau = tm.moments(q, u, a, data.loads)[:, 3]
    # moments are affine in c: M = M(0) + K c
    zero = np.zeros((len(q), act.n_synergies))
    passive = act.evaluate(tm, q, u, zero)[0][:, 0]
    K = np.column_stack([act.evaluate(tm, q, u, np.eye(4)[[k] * len(q)])[0][:, 0] - passive
                         for k in range(4)])
    assert K[:, 0].max() < 0 < K[:, 1].min() and K[:, 2].max() < 0 < K[:, 3].min()
    # the left side at known smooth levels, the right side makes up the rest of the moment
    phase = np.linspace(0, 2 * np.pi, len(q))
    c_l = np.column_stack([0.05 + 0.03 * np.sin(phase), 0.06 + 0.02 * np.cos(phase)])
    R, d = tau - passive - np.einsum("ns,ns->n", K[:, 2:], c_l), 4.0
    c = np.column_stack([(np.sqrt(R ** 2 + d ** 2) - R) / (2 * -K[:, 0]),
                         (np.sqrt(R ** 2 + d ** 2) + R) / (2 * K[:, 1]), c_l])
    np.testing.assert_allclose(act.evaluate(tm, q, u, c)[0][:, 0], tau, atol=1e-9)
    r = ocp.track(PLANAR, data, mesh_intervals=20, contact_threshold=1.0, show_progress=False,
                  muscles=act, synergy_activations=c, synergy_activation_error=0.05)
    report = sa.tracking_report(r, seconds=1.0)
    assert report["status"] in sa.CONVERGED and report["accepted"]
    assert report["max_constraint_violation"] < 1e-6
    assert report["max_residual_force"] < 1e-6 and report["max_residual_moment"] < 1e-6
    assert report["max_muscle_moment_error"] < 1e-6
    assert report["max_coordinate_rmse_deg"] < 0.05
    np.testing.assert_allclose(r.synergy_activations, c[::5], atol=3e-3)
    np.testing.assert_allclose(r.muscle_moments[:, 0], r.torques[:, 0], atol=1e-6)


def test_parameters_right_calibrated_left_transferred_lower_back_from_the_model():
    from nmsm.trunk_muscles import LOWER_BACK_MUSCLES, sample_model

    model = sample_model()
    right = muscle.MuscleParameters.from_osim(model, ["glmax1_r", "soleus_r"])

    class Calibrated:            # an MTP result: its calibrated values replace the model's
        @staticmethod
        def muscle_parameters(p):
            return muscle.MuscleParameters(p.names, p.max_isometric_force * 1.3,
                                           p.optimal_fiber_length * 0.9,
                                           p.tendon_slack_length * 1.05,
                                           p.pennation_angle_at_optimal)

    p = sa.full_body_parameters(Calibrated(), right, model)
    assert p.names == ["glmax1_r", "soleus_r", "glmax1_l", "soleus_l", *LOWER_BACK_MUSCLES]
    np.testing.assert_allclose(p.max_isometric_force[:2], 1.3 * right.max_isometric_force)
    np.testing.assert_allclose(p.optimal_fiber_length[2:4], 0.9 * right.optimal_fiber_length)
    np.testing.assert_allclose(p.tendon_slack_length[2:4], 1.05 * right.tendon_slack_length)
    back = muscle.MuscleParameters.from_osim(model, list(LOWER_BACK_MUSCLES))
    for key in muscle.MuscleParameters._ARRAYS:
        np.testing.assert_array_equal(getattr(p, key)[4:], getattr(back, key))
    # the model's own left leg differs from the transferred one (the transfer matters)
    own_left = muscle.MuscleParameters.from_osim(model, ["glmax1_l", "soleus_l"])
    assert np.abs(p.max_isometric_force[2:4] - own_left.max_isometric_force).max() > 1.0


def test_tracking_model_moments_are_the_inverse_dynamics_of_the_cycle():
    data, (q, u, a) = synthetic_cycle()
    tm = ocp.TorqueDrivenModel(PLANAR, data.load_bodies)
    moments = sa.tracking_model_moments(tm, data)
    assert list(moments.columns) == [f"{c}_moment" for c in tm.actuated]
    np.testing.assert_allclose(moments.index.to_numpy(), data.time, atol=1e-12)
    exact = tm.moments(q, u, a, data.loads)[:, tm.actuated_index]
    scale = np.ptp(exact)
    assert scale > 1.0
    # splines of the sampled motion against the analytic derivatives (less exact at the
    # cycle's ends, where the spline has no neighbours)
    np.testing.assert_allclose(moments.to_numpy()[5:-5], exact[5:-5], atol=2e-3 * scale)
    np.testing.assert_allclose(moments.to_numpy(), exact, atol=4e-2 * scale)
    coarse = sa.tracking_model_moments(tm, data, frames=20)
    np.testing.assert_allclose(coarse.to_numpy()[1:-1], exact[5:-5:5], atol=2e-3 * scale)
