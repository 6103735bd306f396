"""nmsm.ocp: synergy-driven design with modeled foot contact (``design(..., contact=...,
muscles=...)``, the reference pipeline's post-surgery prediction).

Oracles: the rocking planar foot of tests/test_ocp.py (springs under the hindfoot, a toe
hinge) with three muscles of known geometry on the toe hinge; its modeled-contact
synergy-driven tracking solution is feasible for the design at unit strength and matches
every target there (only the jerk term costs), so the design must return it. With a
muscle removed, the numpy rigid-tendon muscle model (independent of CasADi) gives the
muscle moment from the design's activations, which must equal the inverse-dynamics toe
moment with the springs' loads (OpenSim's InverseDynamicsSolver via the worker), with
zero root residuals.
"""
from __future__ import annotations

import numpy as np
import pytest

from nmsm import ocp, opensim_bridge
from nmsm.errors import DataError, SettingsError

from test_ocp import SYNERGY_WEIGHTS, planar_foot, rocking_foot, three_muscles  # noqa: F401

TOE = 3          # index of toe_angle among the free coordinates


def toe_muscles():
    """Three muscles on the toe hinge: a flexor and an extensor with constant moment arms
    (lengths 0.3 -+ 0.01 q) and a quadratic one, with the two fixed synergies of
    tests/test_ocp.py."""
    return three_muscles("toe_angle", slopes=(-0.01, 0.01, 0.004), curvature=0.004,
                         sampled=(-0.9, 0.9), max_isometric_force=(300.0, 300.0, 200.0))


def numpy_toe_moment(muscles, q, u, activations, scales):
    """Toe moment (N m) of the muscles by the numpy surrogate and rigid-tendon model."""
    from nmsm import muscle

    lengths, arms, velocities = muscles.surrogate.geometry(q[:, [TOE]], u[:, [TOE]])
    forces = muscle.muscle_tendon_force(activations, lengths, velocities, muscles.parameters)
    return np.sum(arms[:, :, 0] * forces * np.asarray(scales), axis=1)


def consistent_synergy_activations(muscles, q, u, tau):
    """Synergy activations (n, 2) whose muscles give the toe moment ``tau`` at (q, u): the
    moment is affine in c, M = M_passive + K c; the residual R = tau - M_passive is split
    between the two synergies (both positive, c = (sqrt(R^2 + d^2) -+ R) / (2 |K_s|))."""
    zeros, ones = np.zeros((len(q), 3)), np.ones((len(q), 3))
    passive = numpy_toe_moment(muscles, q, u, zeros, 1.0)
    per_muscle = np.column_stack([numpy_toe_moment(muscles, q, u, np.eye(3)[[m] * len(q)], 1.0)
                                  - passive for m in range(3)])
    K = per_muscle @ SYNERGY_WEIGHTS.T
    s = np.sign(K[0])
    assert s[0] != s[1] and np.all(np.sign(K) == s)        # opposing synergies
    R, d = tau - passive, 0.2
    neg, pos = (0, 1) if s[0] < 0 else (1, 0)
    c = np.zeros((len(q), 2))
    c[:, neg] = (np.sqrt(R ** 2 + d ** 2) - R) / (2 * np.abs(K[:, neg]))
    c[:, pos] = (np.sqrt(R ** 2 + d ** 2) + R) / (2 * np.abs(K[:, pos]))
    return c


@pytest.fixture(scope="module")
def synergy_contact(rocking_foot):
    """Modeled-contact synergy-driven tracking of the rocking foot, the synergy
    activations to track made consistent with the torque-driven tracking's toe moment."""
    rf = rocking_foot
    r, tm, cm, data = rf["tracking"], rf["model"], rf["contact"], rf["data"]
    muscles = toe_muscles()
    q = np.column_stack([np.interp(data.time, r.time, r.coordinates[:, i]) for i in range(4)])
    u = np.column_stack([np.interp(data.time, r.time, r.speeds[:, i]) for i in range(4)])
    tau = np.interp(data.time, r.time, r.torques[:, 0])
    c = consistent_synergy_activations(muscles, q, u, tau)
    assert (c @ SYNERGY_WEIGHTS).max() < 0.8        # activations well within [0, 1]
    ref = ocp.track(tm, data, mesh_intervals=20, contact=cm, muscles=muscles,
                    synergy_activations=c, synergy_activation_error=0.05,
                    show_progress=False)
    assert isinstance(ref, ocp.SynergyTrackingResult) and ref.solver["success"]
    return dict(rf, reference=ref, muscles=muscles)


def test_unit_strength_design_with_contact_returns_the_reference(synergy_contact):
    sc = synergy_contact
    ref, tm, cm = sc["reference"], sc["model"], sc["contact"]
    d = ocp.design(tm, sc["data"], ref, contact=cm, muscles=toe_muscles(), show_progress=False)
    assert isinstance(d, ocp.SynergyTrackingResult) and d.kind == "design"
    assert d.solver["success"] and d.solver["max_constraint_violation"] < 1e-6
    assert d.settings["targets"] == "normalized time"
    assert d.settings["contact_elements"] == cm.n_elements
    assert d.metrics["strength"] == {"flexor": 1.0, "extensor": 1.0, "quadratic": 1.0}
    assert abs(d.metrics["final_time_change_percent"]) < 0.05
    assert np.abs(d.coordinates - ref.coordinates)[:, [0, 3]].max() < 1e-3      # rad
    assert np.abs(d.coordinates - ref.coordinates)[:, [1, 2]].max() < 1e-4      # m
    np.testing.assert_allclose(d.synergy_activations, ref.synergy_activations, atol=2e-3)
    np.testing.assert_allclose(d.ground_reactions, ref.ground_reactions,
                               atol=0.01 * np.abs(ref.ground_reactions).max())


def test_removed_muscle_with_contact_has_no_force_and_stays_consistent(synergy_contact):
    """Removing the quadratic muscle changes the solution, yet the remaining muscles' numpy moment
    equals OpenSim's inverse-dynamics toe moment with the springs' loads, the root
    residuals are zero and the activations stay within [0, 1]."""
    sc = synergy_contact
    ref, tm, cm, muscles = sc["reference"], sc["model"], sc["contact"], sc["muscles"]
    d = ocp.design(tm, sc["data"], ref, contact=cm, muscles=muscles,
                   strength={"quadratic": 0.0}, show_progress=False)
    assert d.solver["success"] and d.solver["max_constraint_violation"] < 1e-6
    assert d.metrics["strength"]["quadratic"] == 0.0
    assert d.activations.min() >= -1e-6 and d.activations.max() <= 1 + 1e-6
    scales = [1.0, 1.0, 0.0]
    moment = numpy_toe_moment(muscles, d.coordinates, d.speeds, d.activations, scales)
    with_removed = numpy_toe_moment(muscles, d.coordinates, d.speeds, d.activations, 1.0)
    assert np.abs(with_removed - moment).max() > 0.05         # its force is gone
    np.testing.assert_allclose(moment, d.torques[:, 0], atol=1e-5)
    np.testing.assert_allclose(d.muscle_moments[:, 0], moment, atol=1e-6)
    loads = cm.loads(d.coordinates, d.speeds)
    opensim_loads = [dict(body=b, force=loads[:, 9 * k:9 * k + 3],
                          point=loads[:, 9 * k + 3:9 * k + 6],
                          torque=loads[:, 9 * k + 6:9 * k + 9]) for k, b in enumerate(cm.bodies)]
    tau = opensim_bridge.call("dynamics.inverse_dynamics", tm.skeleton.path,
                              d.coordinates, d.speeds, d.accelerations, opensim_loads)
    assert np.abs(tau[:, :3]).max() < 1e-5
    np.testing.assert_allclose(tau[:, 3], moment, atol=1e-5)
    # the synergies compensate: the design differs from the reference
    assert np.abs(d.synergy_activations - ref.synergy_activations).max() > 1e-3
    np.testing.assert_allclose(cm.reactions(d.coordinates, d.speeds, d.load_points),
                               d.ground_reactions, atol=1e-6)


def test_synergy_design_with_contact_input_errors(synergy_contact):
    sc = synergy_contact
    ref, tm, cm, data = sc["reference"], sc["model"], sc["contact"], sc["data"]
    torque_driven = sc["tracking"]
    with pytest.raises(DataError, match="synergy-driven reference"):
        ocp.design(tm, data, torque_driven, contact=cm, muscles=toe_muscles(),
                   show_progress=False)
    free = ocp.SynergyTrackingResult(**{**ref.__dict__, "settings": {
        k: v for k, v in ref.settings.items() if not k.startswith("contact")} | {
        "contact_threshold": 10.0}})
    with pytest.raises(DataError, match="free \\(tracked\\) ground reactions"):
        ocp.design(tm, data, free, contact=cm, muscles=toe_muscles(), show_progress=False)
    with pytest.raises(SettingsError, match="need muscles"):
        ocp.design(tm, data, torque_driven, contact=cm, strength={"flexor": 0.0})
    with pytest.raises(SettingsError, match="not a muscle"):
        ocp.design(tm, data, ref, contact=cm, muscles=toe_muscles(),
                   strength_bounds={"soleus": (0.5, 1.0)})
    with pytest.raises(SettingsError, match="0 <= lower < upper"):
        ocp.design(tm, data, ref, contact=cm, muscles=toe_muscles(),
                   strength_bounds={"flexor": (1.0, 0.5)})
    with pytest.raises(SettingsError, match="not a muscle-actuated coordinate"):
        ocp.design(tm, data, ref, contact=cm, muscles=toe_muscles(),
                   assistive_torques={"foot_ty": 1.0})


def test_optimized_strength_and_assistive_torque_with_contact(synergy_contact):
    """An optimized strength scale stays within its bounds, an assistive toe torque within
    its bound, and the numpy muscle moment with the optimized scale plus the assistive
    torque equals the inverse-dynamics toe moment of the design."""
    sc = synergy_contact
    ref, tm, cm, muscles = sc["reference"], sc["model"], sc["contact"], sc["muscles"]
    d = ocp.design(tm, sc["data"], ref, contact=cm, muscles=muscles,
                   strength_bounds={"extensor": (0.5, 1.5)}, activation_effort_error=0.5,
                   assistive_torques={"toe_angle": 0.2}, assistive_nodes=4,
                   show_progress=False)
    assert d.solver["success"] and d.solver["max_constraint_violation"] < 1e-6
    scale = d.metrics["strength"]["extensor"]
    assert 0.5 - 1e-8 <= scale <= 1.5 + 1e-8 and abs(scale - 1.0) > 1e-3
    assist = np.asarray(d.metrics["assistive_torques"]["toe_angle"])
    assert np.abs(assist).max() <= 0.2 + 1e-8
    moment = numpy_toe_moment(muscles, d.coordinates, d.speeds, d.activations,
                              [1.0, scale, 1.0])
    tau = cm.moments(d.coordinates, d.speeds, d.accelerations)
    np.testing.assert_allclose(moment + assist, tau[:, TOE], atol=1e-5)
    assert d.metrics["max_muscle_moment_error"] < 1e-5


# ------------------------------------------------------------ fixed interventions (the challenge)
EXO_KNOTS = [0.15, -0.05, 0.2, 0.0]             # N m on toe_angle at phases 0, 1/4, 1/2, 3/4
ORTHOSIS = (0.8, 0.05)                          # N m/rad, rad
STIMULATION = {"flexor": (0.12, [(0.2, 0.55)])}  # added excitation inside 20-55 % of the cycle


def test_fixed_interventions_with_contact_are_kinetically_consistent(synergy_contact):
    """A prescribed toe torque profile, an orthosis spring and stimulation of one muscle:
    the numpy muscle moment from the design's activations plus the torque profile (linear
    between its knots, periodic) plus ``-k (q - q0)`` at the design's angles equals the toe
    moment of nmsm.dynamics' inverse dynamics with the springs' loads (root residuals
    zero); the activations are the synergies' plus the stated excitation, within [0, 1]."""
    from nmsm import dynamics

    sc = synergy_contact
    ref, tm, cm, muscles = sc["reference"], sc["model"], sc["contact"], sc["muscles"]
    d = ocp.design(tm, sc["data"], ref, contact=cm, muscles=muscles,
                   exoskeleton_torque={"toe_angle": EXO_KNOTS}, orthosis={"toe_angle": ORTHOSIS},
                   stimulation=STIMULATION, show_progress=False)
    assert d.solver["success"] and d.solver["max_constraint_violation"] < 1e-6
    phase = (d.time - d.time[0]) / (d.time[-1] - d.time[0])
    exo = np.interp(phase, [0, 0.25, 0.5, 0.75, 1.0], EXO_KNOTS + EXO_KNOTS[:1])
    spring = -ORTHOSIS[0] * (d.coordinates[:, TOE] - ORTHOSIS[1])
    np.testing.assert_allclose(d.metrics["intervention_moments"]["toe_angle"], exo + spring,
                               atol=1e-9)
    excitation = np.zeros((len(phase), 3))
    excitation[(phase >= 0.2) & (phase < 0.55), 0] = 0.12
    assert excitation[:, 0].sum() > 0.12 * 5                 # several nodes stimulated
    np.testing.assert_allclose(d.activations, d.synergy_activations @ SYNERGY_WEIGHTS +
                               excitation, atol=1e-9)
    assert d.activations.min() >= -1e-6 and d.activations.max() <= 1 + 1e-6
    moment = numpy_toe_moment(muscles, d.coordinates, d.speeds, d.activations, 1.0)
    loads = cm.loads(d.coordinates, d.speeds)
    tau = dynamics.skeleton(tm.skeleton.path).inverse_dynamics(
        d.coordinates, d.speeds, d.accelerations,
        [dict(body=b, force=loads[:, 9 * k:9 * k + 3], point=loads[:, 9 * k + 3:9 * k + 6],
              torque=loads[:, 9 * k + 6:9 * k + 9]) for k, b in enumerate(cm.bodies)])
    assert np.abs(tau[:, :3]).max() < 1e-5
    np.testing.assert_allclose(moment + exo + spring, tau[:, TOE], atol=1e-5)
    assert np.abs(exo + spring).max() > 0.1                  # the interventions matter
    assert d.metrics["max_muscle_moment_error"] < 1e-5
    assert d.settings["stimulation"] == {"flexor": [0.12, [[0.2, 0.55]]]}
    assert d.settings["orthosis"] == {"toe_angle": list(ORTHOSIS)}


def test_zero_interventions_reproduce_the_plain_design(synergy_contact):
    """Zero torque knots, a zero-stiffness orthosis and zero-amplitude stimulation leave
    the design (a weakened muscle, so it differs from the reference) unchanged to solver
    tolerance."""
    sc = synergy_contact
    ref, tm, cm, muscles = sc["reference"], sc["model"], sc["contact"], sc["muscles"]
    kw = dict(contact=cm, muscles=muscles, strength={"quadratic": 0.5}, show_progress=False)
    plain = ocp.design(tm, sc["data"], ref, **kw)
    zero = ocp.design(tm, sc["data"], ref, exoskeleton_torque={"toe_angle": [0.0] * 4},
                      orthosis={"toe_angle": (0.0, 0.3)},
                      stimulation={"extensor": (0.0, [(0.1, 0.9)])}, **kw)
    assert plain.solver["success"] and zero.solver["success"]
    assert np.abs(plain.synergy_activations - ref.synergy_activations).max() > 1e-3
    np.testing.assert_allclose(zero.coordinates, plain.coordinates, atol=1e-6)
    np.testing.assert_allclose(zero.synergy_activations, plain.synergy_activations, atol=1e-6)
    np.testing.assert_allclose(zero.activations, plain.activations, atol=1e-6)
    assert abs(zero.final_time - plain.final_time) < 1e-6
    np.testing.assert_allclose(zero.metrics["intervention_moments"]["toe_angle"], 0.0)


def test_fixed_intervention_input_errors(synergy_contact):
    sc = synergy_contact
    ref, tm, cm, data = sc["reference"], sc["model"], sc["contact"], sc["data"]
    kw = dict(contact=cm, muscles=toe_muscles(), show_progress=False)
    with pytest.raises(SettingsError, match="exoskeleton_torque: 'foot_ty' is not a "
                                            "muscle-actuated coordinate"):
        ocp.design(tm, data, ref, exoskeleton_torque={"foot_ty": [1.0, 0.0]}, **kw)
    with pytest.raises(SettingsError, match="at least 2 finite knot values"):
        ocp.design(tm, data, ref, exoskeleton_torque={"toe_angle": [1.0]}, **kw)
    with pytest.raises(SettingsError, match=r"orthosis\['toe_angle'\]: the stiffness must"):
        ocp.design(tm, data, ref, orthosis={"toe_angle": (-1.0, 0.0)}, **kw)
    with pytest.raises(SettingsError, match="stimulation: 'soleus' is not a muscle"):
        ocp.design(tm, data, ref, stimulation={"soleus": (0.1, [(0.0, 0.5)])}, **kw)
    with pytest.raises(SettingsError, match=r"amplitude must lie within \[0, 1\], got 1.5"):
        ocp.design(tm, data, ref, stimulation={"flexor": (1.5, [(0.0, 0.5)])}, **kw)
    with pytest.raises(SettingsError, match="0 <= start < end <= 1, got \\(0.6, 0.4\\)"):
        ocp.design(tm, data, ref, stimulation={"flexor": (0.1, [(0.6, 0.4)])}, **kw)
    with pytest.raises(SettingsError, match="need muscles"):
        ocp.design(tm, data, sc["tracking"], contact=cm, orthosis={"toe_angle": (1.0, 0.0)})


def test_a_design_with_interventions_is_deterministic(synergy_contact):
    """The challenge's prediction is this design from a fixed start with fixed solver
    settings: solved twice, the same solution (to 1e-9, the score's 1e-6 with margin)."""
    sc = synergy_contact
    ref, tm, cm, muscles = sc["reference"], sc["model"], sc["contact"], sc["muscles"]
    kw = dict(contact=cm, muscles=muscles, exoskeleton_torque={"toe_angle": EXO_KNOTS},
              orthosis={"toe_angle": ORTHOSIS}, stimulation=STIMULATION,
              strength={"extensor": 0.7}, show_progress=False)
    first, second = (ocp.design(tm, sc["data"], ref, **kw) for _ in range(2))
    assert first.solver["iterations"] == second.solver["iterations"]
    for name in ("coordinates", "synergy_activations", "activations", "ground_reactions"):
        np.testing.assert_allclose(getattr(second, name), getattr(first, name), rtol=0,
                                   atol=1e-9, err_msg=name)
    assert abs(first.final_time - second.final_time) < 1e-9
