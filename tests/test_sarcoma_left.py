"""nmsm.sarcoma on the left (operated) side of the full-body model: the resected set, the
psoas_l scaling and the sweep's use of the set-up's side.

Oracles: a synthetic full-body actuation (both legs and the lower back, random quadratic
geometry per group, identity synergy vectors) whose moments are recomputed with each
group surrogate's numpy geometry and the numpy rigid-tendon model of :mod:`nmsm.muscle`
times the expected strength scales; the lower-back model's own muscle groups for the
names; a recording design function for the scales a sweep case hands to the design.
"""
from __future__ import annotations

import numpy as np
import pytest

from nmsm import muscle, ocp, sarcoma, sarcoma_actuation as sa, sarcoma_sweep as S
from nmsm.errors import ModelError, SettingsError

from test_sarcoma_full_body import group_surrogate

HIP_L = ["hip_flexion_l", "hip_adduction_l", "hip_rotation_l"]
HIP_R = ["hip_flexion_r", "hip_adduction_r", "hip_rotation_r"]
#: the left study's removed muscles, written out (the oracle of resected_muscles("l"))
LEFT_RESECTED = ["iliacus_l", "glmed1_l", "glmed2_l", "glmed3_l", "glmin1_l", "glmin2_l",
                 "glmin3_l", "tfl_l", "sart_l", "recfem_l", "ercspn_l"]
RIGHT = ["iliacus_r", "psoas_r", "glmed1_r", "glmax1_r"]
LEFT = LEFT_RESECTED[:-1] + ["psoas_l", "glmax1_l", "addlong_l"]
BACK = ["ercspn_r", "intobl_r", "extobl_r", "ercspn_l", "intobl_l", "extobl_l"]


def _spans(names, hip, knee):
    return [hip + [knee] if m.startswith(("recfem", "sart")) else list(hip) for m in names]


@pytest.fixture(scope="module")
def full_body():
    """Synthetic groups, their actuation on the full-body coordinates and the model."""
    from nmsm.trunk_muscles import sample_model

    rng = np.random.default_rng(11)
    groups = {"right_leg": (RIGHT, _spans(RIGHT, HIP_R, "knee_angle_r")),
              "left_leg": (LEFT, _spans(LEFT, HIP_L, "knee_angle_l")),
              "lower_back": (BACK, [list(sa.LUMBAR_COORDINATES)] * len(BACK))}
    surrogates = {g: group_surrogate(names, spans, sa.GROUP_COORDINATES[g], rng)
                  for g, (names, spans) in groups.items()}
    names = RIGHT + LEFT + BACK
    n = len(names)
    params = muscle.MuscleParameters(names, rng.uniform(300, 1500, n), rng.uniform(0.05, 0.12, n),
                                     rng.uniform(0.15, 0.25, n), np.zeros(n))
    act = ocp.MuscleActuation(list(sa.FULL_BODY_COORDINATES), sa.combine_surrogates(surrogates),
                              params, np.eye(n))
    model = ocp.TorqueDrivenModel(sample_model(), ["calcn_r", "calcn_l"])
    return act, surrogates, params, model


def _oracle(act, surrogates, params, model, q, u, a, scales):
    """Moments on act.coordinates from each group's numpy geometry and forces x scales."""
    out = np.zeros((len(q), len(act.coordinates)))
    for s in surrogates.values():
        cols = [act.muscle_names.index(m) for m in s.muscle_names]
        coords = list(s.coordinate_names)
        lengths, arms, velocities = s.geometry(q[:, [model.index[c] for c in coords]],
                                               u[:, [model.index[c] for c in coords]])
        forces = muscle.muscle_tendon_force(a[:, cols], lengths, velocities,
                                            params.subset(list(s.muscle_names))) * scales[cols]
        out[:, [act.coordinates.index(c) for c in coords]] += np.einsum("nmc,nm->nc", arms,
                                                                         forces)
    return out


def test_the_left_resected_set_is_table_4_2_on_the_left_plus_the_erector_spinae():
    assert sarcoma.resected_muscles("l") == LEFT_RESECTED
    assert sarcoma.resected_muscles() == LEFT_RESECTED          # the operated side: left
    assert sarcoma.resected_muscles("r", lower_back=False) == sarcoma.RESECTED_MUSCLES
    assert sarcoma.resected_muscles("r") == sarcoma.RESECTED_MUSCLES + ["ercspn_r"]
    assert sarcoma.psoas_muscle("l") == "psoas_l" and sarcoma.psoas_muscle() == sarcoma.PSOAS
    # obliques kept; every removed name is a muscle of the lower-back model's left side
    from nmsm.mtp import read_osim_groups
    from nmsm.trunk_muscles import sample_model

    groups = read_osim_groups(sample_model())
    left_side = set(groups["left_leg"]) | set(groups["lower_back_l"])
    assert set(LEFT_RESECTED) <= left_side and "psoas_l" in groups["left_leg"]
    assert {"intobl_l", "extobl_l"} <= set(groups["lower_back_l"])
    assert not {"intobl_l", "extobl_l"} & set(sarcoma.resected_muscles("l"))
    # the right-side defaults compute what they did
    assert sarcoma.surgery_scales(0.5) == {**{m: 0.0 for m in sarcoma.RESECTED_MUSCLES},
                                           "psoas_r": 0.5}
    left = sarcoma.surgery_scales(1.5, LEFT_RESECTED, "psoas_l")
    assert left == {**{m: 0.0 for m in LEFT_RESECTED}, "psoas_l": 1.5}


def test_left_resection_removes_exactly_the_listed_muscles_and_scales_psoas_l(full_body):
    act, surrogates, params, model = full_body
    rng = np.random.default_rng(4)
    n = 6
    q = rng.uniform(-0.3, 0.3, (n, len(model.free)))
    u = rng.uniform(-1.5, 1.5, (n, len(model.free)))
    a = rng.uniform(0.05, 0.9, (n, len(act.muscle_names)))
    before, _ = act.evaluate(model, q, u, a)
    right_rows = [act.coordinates.index(c) for c in sa.RIGHT_LEG_COORDINATES]
    for psoas in (0.0, 0.5, 1.5):
        post = sarcoma.post_surgery_actuation(act, psoas, sarcoma.resected_muscles("l"),
                                              sarcoma.psoas_muscle("l"))
        expected = np.array([0.0 if m in LEFT_RESECTED else psoas if m == "psoas_l" else 1.0
                             for m in act.muscle_names])
        np.testing.assert_array_equal(post.strength_vector(), expected)
        assert post.strength_vector()[act.muscle_names.index("psoas_r")] == 1.0
        moments, activations = post.evaluate(model, q, u, a)
        np.testing.assert_allclose(activations, a, atol=1e-12)
        oracle = _oracle(act, surrogates, params, model, q, u, a, expected)
        np.testing.assert_allclose(moments, oracle, rtol=1e-9, atol=1e-9)
        # the right leg's moments are untouched, the left hip's and the lumbar's change
        np.testing.assert_allclose(moments[:, right_rows], before[:, right_rows], rtol=1e-12,
                                   atol=1e-12)
        changed = np.abs(before - moments).max(axis=0)
        for c in HIP_L:
            assert changed[act.coordinates.index(c)] > 1.0, (psoas, c)
        # ercspn_l gone: the lumbar moments change (small synthetic arms)
        assert changed[[act.coordinates.index(c) for c in sa.LUMBAR_COORDINATES]].max() > 0.05
    np.testing.assert_array_equal(act.strength_vector(), np.ones(len(act.muscle_names)))


def test_bad_names_raise(full_body):
    act, surrogates, params, _ = full_body
    with pytest.raises(SettingsError, match="side must be 'r' or 'l'"):
        sarcoma.resected_muscles("left")
    with pytest.raises(SettingsError, match="side must be 'r' or 'l'"):
        sarcoma.psoas_muscle("x")
    with pytest.raises(ModelError, match="psoas_x"):
        sarcoma.post_surgery_actuation(act, 1.0, LEFT_RESECTED, psoas="psoas_x")
    with pytest.raises(ModelError, match="glmin1_x"):
        sarcoma.post_surgery_actuation(act, 1.0, LEFT_RESECTED + ["glmin1_x"], "psoas_l")
    with pytest.raises(SettingsError, match="psoas_l is the studied muscle"):
        sarcoma.post_surgery_actuation(act, 1.0, LEFT_RESECTED + ["psoas_l"], "psoas_l")
    # a right-leg-only muscle set has no left muscles to remove
    right_only = ocp.MuscleActuation(list(sa.RIGHT_LEG_COORDINATES), surrogates["right_leg"],
                                     params.subset(RIGHT), np.eye(len(RIGHT)))
    with pytest.raises(ModelError, match="iliacus_l"):
        sarcoma.post_surgery_actuation(right_only, 1.0, LEFT_RESECTED, "psoas_l")


# ------------------------------------------------------------- the sweep's left side
_SETUP = {}


def recorded_setup(cache_folder=None):
    """A set-up whose muscles are the synthetic full-body actuation, left side operated."""
    s = _SETUP["setup"]
    return S.SweepSetup(None, None, None, s["muscles"], 70.0, {"contact": "modeled"}, 100.0,
                        s["outcomes"], resected=LEFT_RESECTED, psoas="psoas_l")


class _Result:
    solver = {"status": "Solve_Succeeded", "iterations": 7, "max_constraint_violation": 1e-9}


def test_a_sweep_case_scales_the_setups_psoas_and_removes_its_resected_set(full_body, tmp_path,
                                                                           monkeypatch):
    act = full_body[0]
    calls = []

    def design(model, data, reference, muscles=None, strength=None, results_dir=None,
               show_progress=False, **options):
        calls.append(dict(strength=dict(strength), options=options))
        return _Result()

    def outcome(result, post, body_mass):
        return {"psoas_l_strength": float(post.strength_vector()[
            post.muscle_names.index("psoas_l")]),
            "removed": float(sum(post.strength_vector() == 0.0))}

    _SETUP["setup"] = dict(muscles=act, outcomes=outcome)
    monkeypatch.setattr(ocp, "design", design)
    out = S.sweep_case(tmp_path / "psoas_050", "test_sarcoma_left:recorded_setup", 0.5)
    assert out["converged"] and out["message"] == "IPOPT Solve_Succeeded"
    assert calls[0]["strength"] == {**{m: 0.0 for m in LEFT_RESECTED}, "psoas_l": 0.5}
    assert calls[0]["options"] == {"contact": "modeled"}
    assert out["outcomes"]["psoas_l_strength"] == 0.5
    assert out["outcomes"]["removed"] == len(LEFT_RESECTED)
    assert out["outcomes"]["iterations"] == 7
    # a sweep's own resected list replaces the set-up's; psoas_l is still the scaled one
    out = S.sweep_case(tmp_path / "psoas_000", "test_sarcoma_left:recorded_setup", 0.0,
                       resected=["tfl_l"])
    assert calls[1]["strength"] == {"tfl_l": 0.0, "psoas_l": 0.0}
    assert out["outcomes"]["removed"] == 2
    # a bad name in the sweep's list fails the case before any design
    with pytest.raises(ModelError, match="tfl_x"):
        S.sweep_case(tmp_path / "bad", "test_sarcoma_left:recorded_setup", 1.0,
                     resected=["tfl_x"])
    assert len(calls) == 2
