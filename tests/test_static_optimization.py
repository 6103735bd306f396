"""nmsm.static_optimization: analytical QPs, the sample cycle, and qpOASES on the same problems;
elastic-tendon static optimization against the NumPy elastic-tendon integrator and the rigid SO."""
import json
import logging
import shutil

import numpy as np
import pytest

from nmsm import io, muscle
from nmsm import static_optimization as so
from nmsm.datasets import uf_subject_3
from nmsm.errors import DataError, SolverError

ROOT = uf_subject_3()
MA = ROOT / "preprocessed" / "MAData" / "gait_1"
COORDS = ["hip_flexion_r", "knee_angle_r", "ankle_angle_r"]
OSIMX = ROOT / "reference_results" / "mtp" / "MTPResultsV3" / "UF_Subject_3_reduced_muscles_mtp.osimx"


@pytest.fixture(scope="module")
def cycle():
    lengths = io.read_storage(MA / "gait_1_Length.sto")
    speeds = io.read_storage(MA / "gait_1_Velocity.sto")[lengths.columns]
    arms = np.stack([io.read_storage(MA / f"gait_1_MomentArm_{c}.sto")[lengths.columns].to_numpy()
                     for c in COORDS], axis=2)
    moments = io.read_storage(ROOT / "preprocessed" / "IDData" / "gait_1.sto")[
        [f"{c}_moment" for c in COORDS]].to_numpy()
    generic = muscle.MuscleParameters.from_osim(
        ROOT / "models" / "UF_Subject_3_reduced_muscles.osim", list(lengths.columns))
    return lengths, speeds.to_numpy(), arms, moments, generic


def test_read_muscle_analysis_matches_the_files(cycle):
    lengths, speeds, arms, *_ = cycle
    t, names, lmt, vmt, r = so.read_muscle_analysis(MA, "gait_1", COORDS)
    assert names == list(lengths.columns)
    assert np.array_equal(lmt, lengths.to_numpy()) and np.array_equal(vmt, speeds)
    assert np.array_equal(r, arms)
    with pytest.raises(DataError, match="nosuch"):
        so.read_muscle_analysis(MA, "gait_1", COORDS, ["nosuch_r"])


def _params(n):
    return muscle.MuscleParameters([f"m{i}" for i in range(n)], np.full(n, 1000.0),
                                   np.full(n, 0.1), np.full(n, 0.2), np.zeros(n))


def test_moment_model_is_the_muscle_model(cycle):
    lengths, speeds, arms, _, generic = cycle
    a_map, b = so.moment_model(lengths.to_numpy(), speeds, arms, generic)
    act = np.random.default_rng(1).uniform(0, 1, lengths.shape)
    forces = muscle.muscle_tendon_force(act, lengths.to_numpy(), speeds, generic)
    expected = muscle.muscle_moments(forces, arms)
    assert np.einsum("fcm,fm->fc", a_map, act) + b == pytest.approx(expected, rel=1e-12, abs=1e-9)


def test_unconstrained_case_has_the_closed_form_solution():
    # one coordinate, two muscles at optimal length, isometric: moment = A a + b exactly
    p = _params(2)
    lmt = np.array([[0.3, 0.3]])
    arms = np.array([[[0.05], [0.02]]])
    a_map, b = so.moment_model(lmt, np.zeros((1, 2)), arms, p)
    target = b + 20.0
    r_opt = 0.01
    res = so.static_optimization([0.0], lmt, np.zeros((1, 2)), arms, target, p,
                                 reserve_optimal_moment=r_opt)
    # min |a|^2 + (r/r_opt)^2 s.t. A a + r = 20: a = A^T k, r = r_opt^2 k, k = 20/(|A|^2 + r_opt^2)
    big_a = a_map[0, 0]
    k = 20.0 / (big_a @ big_a + r_opt ** 2)
    assert res.activation[0] == pytest.approx(big_a * k, rel=1e-10)
    assert res.reserve_moment[0, 0] == pytest.approx(r_opt ** 2 * k, rel=1e-8)
    assert res.muscle_moment[0, 0] + res.reserve_moment[0, 0] == pytest.approx(target[0, 0], abs=1e-9)


def test_saturated_muscle_leaves_the_deficit_to_the_reserve():
    p = _params(1)
    lmt = np.array([[0.3]])
    arms = np.array([[[0.05]]])
    a_map, b = so.moment_model(lmt, np.zeros((1, 1)), arms, p)
    capacity = a_map[0, 0, 0] + b[0, 0]
    res = so.static_optimization([0.0], lmt, np.zeros((1, 1)), arms, [[capacity + 30.0]], p)
    assert res.activation[0, 0] == pytest.approx(1.0)
    assert res.reserve_moment[0, 0] == pytest.approx(30.0, rel=1e-10)


def test_calibrated_model_reproduces_inverse_dynamics_and_matches_qpoases(cycle):
    lengths, speeds, arms, moments, generic = cycle
    calibrated = so.read_osimx_parameters(OSIMX, generic)
    res = so.static_optimization(lengths.index.to_numpy(), lengths.to_numpy(), speeds, arms,
                                 moments, calibrated, COORDS)
    # feasible everywhere: muscles alone reproduce the moments within 1e-3 N m
    assert np.abs(res.moment_error).max() < 1e-3
    assert np.all((res.activation >= 0) & (res.activation <= 1))
    a_map, b = so.moment_model(lengths.to_numpy(), speeds, arms, calibrated)
    act, reserve = so.solve_with_qpoases(a_map, b, moments)
    assert np.abs(act - res.activation).max() < 1e-7
    assert np.abs(reserve - res.reserve_moment).max() < 1e-7


def test_generic_model_needs_reserves_and_matches_qpoases(cycle):
    lengths, speeds, arms, moments, generic = cycle
    res = so.static_optimization(lengths.index.to_numpy(), lengths.to_numpy(), speeds, arms,
                                 moments, generic, COORDS)
    # muscle + reserve always equals the inverse-dynamics moment
    assert res.muscle_moment + res.reserve_moment == pytest.approx(moments, abs=1e-6)
    a_map, b = so.moment_model(lengths.to_numpy(), speeds, arms, generic)
    act, reserve = so.solve_with_qpoases(a_map, b, moments)
    assert np.abs(act - res.activation).max() < 1e-6
    assert np.abs(reserve - res.reserve_moment).max() < 1e-6
    table = res.table()
    assert list(table.columns[-3:]) == [f"{c}_reserve" for c in COORDS]


def test_result_save_and_load(cycle, tmp_path):
    lengths, speeds, arms, moments, generic = cycle
    res = so.static_optimization(lengths.index.to_numpy()[:5], lengths.to_numpy()[:5],
                                 speeds[:5], arms[:5], moments[:5], generic, COORDS)
    back = so.StaticOptimizationResult.load(res.save(tmp_path / "so"))
    assert back.muscle_names == res.muscle_names and back.coordinate_names == COORDS
    for name in ("time", "activation", "reserve_moment", "muscle_moment", "target_moment",
                 "muscle_force"):
        assert getattr(back, name) == pytest.approx(getattr(res, name), rel=1e-7, abs=1e-9)
    assert not list((tmp_path / "so").glob("*.tmp"))
    assert json.loads((tmp_path / "so" / "result.json").read_text())["phase"] == so.PHASE
    # a folder of an earlier nmsm (static_optimization.json, no phase key) still loads
    legacy = tmp_path / "legacy"
    shutil.copytree(tmp_path / "so", legacy)
    meta = json.loads((legacy / "result.json").read_text())
    (legacy / "result.json").unlink()
    (legacy / "static_optimization.json").write_text(json.dumps(
        {k: v for k, v in meta.items() if k not in ("phase", "version", "nmsm")}))
    assert so.StaticOptimizationResult.load(legacy).activation == pytest.approx(res.activation)
    # corrupt, foreign, empty or incomplete folders: DataError naming them
    (legacy / "static_optimization.json").write_text('{"muscles": ')
    with pytest.raises(DataError, match="static_optimization.json"):
        so.StaticOptimizationResult.load(legacy)
    (legacy / "static_optimization.json").unlink()
    (legacy / "result.json").write_text(json.dumps({"phase": "gcp", "version": 1}))
    with pytest.raises(DataError, match="holds a gcp result"):
        so.StaticOptimizationResult.load(legacy)
    with pytest.raises(DataError, match="does not exist"):
        so.StaticOptimizationResult.load(tmp_path / "nothing")
    (tmp_path / "so" / "forces.sto").unlink()
    with pytest.raises(DataError, match="forces.sto is missing"):
        so.StaticOptimizationResult.load(tmp_path / "so")


def test_osimx_reader(cycle, tmp_path):
    *_, generic = cycle
    calibrated = so.read_osimx_parameters(OSIMX, generic)
    i = calibrated.names.index("bflh_r")
    assert calibrated.optimal_fiber_length[i] == pytest.approx(0.159396355772215)
    assert calibrated.tendon_slack_length[i] == pytest.approx(0.275171632216506)
    assert calibrated.max_isometric_force[i] == pytest.approx(2886.2060738122)
    bad = tmp_path / "bad.osimx"
    bad.write_text("<NMSMPipelineDocument><OsimxModel name='m'><RCNLMuscleSet>"
                   "<RCNLMuscle name='bflh_r'><optimal_fiber_length>x</optimal_fiber_length>"
                   "</RCNLMuscle></RCNLMuscleSet></OsimxModel></NMSMPipelineDocument>")
    with pytest.raises(DataError, match="bflh_r"):
        so.read_osimx_parameters(bad, generic)
    bad.write_text("<a><RCNLMuscle name='bflh_r'/></a>")       # not an .osimx document
    with pytest.raises(DataError, match="not an .osimx file"):
        so.read_osimx_parameters(bad, generic)
    with pytest.raises(DataError, match="geometry"):
        so.moment_model(np.ones((2, 9)), np.ones((3, 9)), np.ones((2, 9, 3)), generic)


def test_frame_where_the_newton_method_used_to_cycle_matches_qpoases():
    # frame 48 of the sample cycle with nmsm's MTP-calibrated model: at λ = 0 every
    # activation sits on its lower bound; treating those as clipped gave a step ~1e4 too
    # long and the iteration cycled (residual 119 N m). Now it converges to qpOASES' answer.
    a_map = np.array([
        [-87.15184554855978, 0.0, -0.8349063646848393, -171.6696587121694, 95.6703021099059,
         53.651747887116464, 0.0, 0.0, 0.0],
        [98.7868668967487, 26.363403304971932, 70.19279100723449, 0.0, 0.0,
         -120.16241916418751, 0.0, 0.0, -64.0731021268811],
        [0.0, 0.0, -207.63894214641465, 0.0, 0.0, 0.0, -348.67715852191907,
         39.65854664135059, 0.0]])[None]
    target = np.array([[34.02166432584184, 13.136240764216408, -79.5632687133689]])
    b = np.zeros_like(target)
    n = a_map.shape[2]
    h = np.concatenate([np.full(n, 2.0), np.full(3, 2.0 / 0.01 ** 2)])
    lb = np.concatenate([np.zeros(n), np.full(3, -np.inf)])
    ub = np.concatenate([np.ones(n), np.full(3, np.inf)])
    x = so._solve_box_qp(h, np.hstack([a_map[0], np.eye(3)]), target[0], lb, ub)
    activation, reserve = so.solve_with_qpoases(a_map, b, target)
    assert np.abs(x[:n] - activation[0]).max() < 1e-9
    assert np.abs(x[n:] - reserve[0]).max() < 1e-9
    # the moments are reproduced by muscles + reserves
    assert np.abs(a_map[0] @ x[:n] + x[n:] - target[0]).max() < 1e-9


# ------------------------------------------------------------------ elastic tendons
def _elastic_problem(n_muscles, n_frames=101, period=1.1):
    """A periodic synthetic cycle: muscles with long compliant tendons (soleus-like first
    muscle) to ones with short tendons, smooth periodic lengths (analytic velocities),
    activations and moment arms about two coordinates."""
    t = np.linspace(0.0, period, n_frames)
    w = 2 * np.pi / period
    fmax = np.array([3000.0, 1500.0, 2200.0, 1200.0])[:n_muscles]
    lopt = np.array([0.05, 0.09, 0.07, 0.11])[:n_muscles]
    lts = np.array([0.25, 0.12, 0.20, 0.08])[:n_muscles]
    alpha = np.array([0.4, 0.1, 0.25, 0.05])[:n_muscles]
    p = muscle.MuscleParameters([f"m{i}" for i in range(n_muscles)], fmax, lopt, lts, alpha)
    phase = 1.3 * np.arange(n_muscles)[None, :]
    lmt = lts * 1.01 + lopt * np.cos(alpha) * (1.0 + 0.08 * np.sin(w * t[:, None] + phase))
    vmt = lopt * np.cos(alpha) * 0.08 * w * np.cos(w * t[:, None] + phase)
    act = (0.25 + 0.15 * np.sin(w * t[:, None] + 0.7 + 2.1 * phase)
           + 0.05 * np.cos(2 * w * t[:, None] + phase))
    base = np.array([[0.04, 0.01], [-0.03, 0.02], [0.02, -0.04], [-0.01, -0.03]])[:n_muscles]
    arms = base[None] * (1 + 0.2 * np.sin(w * t[:, None, None] + np.arange(2)[None, None, :]))
    return t, p, lmt, vmt, act, arms


def _measured(t, p, lmt, vmt, act, arms):
    """'Measured' moments of known activations: NumPy elastic-tendon integrator (20
    substeps per frame, periodic) -> tendon forces -> moments."""
    states = muscle.elastic_tendon_states(t, act, lmt, p, muscle_tendon_velocity=vmt,
                                          substeps=20)
    return states, muscle.muscle_moments(states.tendon_force, arms)


@pytest.fixture(scope="module")
def unique_case():
    t, p, lmt, vmt, act, arms = _elastic_problem(2)
    states, moments = _measured(t, p, lmt, vmt, act, arms)
    res = so.elastic_static_optimization(t, lmt, vmt, arms, moments, p)
    return t, p, lmt, vmt, act, arms, states, moments, res


def test_frame_differences_are_exact_for_periodic_and_quadratic_data():
    n, dt = 41, 0.025
    t = dt * np.arange(n)
    w = 2 * np.pi / (t[-1] - t[0])
    d = so.frame_difference_matrix(n, dt, periodic=True)
    assert d @ np.ones(n) == pytest.approx(np.zeros(n), abs=1e-12)
    # BDF2 of a sine: error (dt w)^2 / 3 relative, at every frame including the wrap
    err = d @ np.sin(w * t) - w * np.cos(w * t)
    assert np.abs(err).max() == pytest.approx(w * (w * dt) ** 2 / 3, rel=0.05)
    d = so.frame_difference_matrix(n, dt, periodic=False)
    assert d @ (t ** 2 - 3 * t) == pytest.approx(2 * t - 3, abs=1e-10)


def test_elastic_so_recovers_known_activations_and_forces(unique_case):
    t, p, lmt, vmt, act, arms, states, moments, res = unique_case
    assert res.solver_status == "Solve_Succeeded"
    # moments within 1e-3 N m, by the muscles (reserves ~0)
    assert np.abs(res.muscle_moment - moments).max() < 1e-3
    assert np.abs(res.reserve_moment).max() < 1e-3
    assert res.max_equilibrium_residual < 1e-6
    # two independent muscles, two coordinates: the moments fix the tendon forces ...
    assert np.abs(res.tendon_force - states.tendon_force).max() < 1e-2
    assert np.abs(res.normalized_fiber_length - states.normalized_fiber_length).max() < 1e-6
    # ... and the equilibrium the activations. Oracle for the NLP's own equations: the
    # integrator's states with the NLP's fibre velocity (frame BDF2 of the tendon stretch)
    d = so.frame_difference_matrix(len(t), t[1] - t[0])
    tendon = states.tendon_length / p.tendon_slack_length
    v_norm = (vmt - p.tendon_slack_length * (d @ tendon)) / (
        np.cos(p.pennation_angle_at_optimal) * p.max_contraction_velocity * p.optimal_fiber_length)
    lm = states.normalized_fiber_length
    oracle = ((states.tendon_force / p.max_isometric_force / np.cos(p.pennation_angle_at_optimal)
               - muscle.passive_force_length(lm))
              / (muscle.active_force_length(lm) * muscle.force_velocity(v_norm)))
    assert np.abs(res.activation - oracle).max() < 1e-6
    # against the true activations the difference is the frame scheme's discretization:
    # 1.5e-4 at 101 frames (second order: 6.0e-4 at 51 frames, 4.0e-5 at 201)
    assert np.abs(res.activation - act).max() < 5e-4
    # not periodic (one-sided second-order differences at the start): the same to 2e-4
    open_cycle = so.elastic_static_optimization(t, lmt, vmt, arms, moments, p, periodic=False)
    assert np.abs(open_cycle.muscle_moment - moments).max() < 1e-3
    assert np.abs(open_cycle.activation - act).max() < 5e-4


def test_elastic_so_with_more_muscles_than_coordinates_reproduces_the_moments():
    t, p, lmt, vmt, act, arms = _elastic_problem(4)
    states, moments = _measured(t, p, lmt, vmt, act, arms)
    res = so.elastic_static_optimization(t, lmt, vmt, arms, moments, p, coordinate_names=["q1", "q2"])
    assert np.abs(res.muscle_moment - moments).max() < 1e-3
    assert np.abs(res.reserve_moment).max() < 1e-3
    assert np.all((res.activation >= -1e-9) & (res.activation <= 1 + 1e-9))
    assert (res.activation < 1e-3).any()  # some muscles switch off (bounds as the rigid SO)
    fib = res.fiber_states
    assert fib.tendon_force == pytest.approx(p.max_isometric_force * muscle.tendon_force_length(
        fib.tendon_length / p.tendon_slack_length), rel=1e-9, abs=1e-9)
    fibre_force = (fib.active_fiber_force + fib.passive_fiber_force) * np.cos(fib.pennation_angle)
    assert np.abs(fibre_force - fib.tendon_force).max() < 1e-6
    floor = so.elastic_static_optimization(t, lmt, vmt, arms, moments, p, minimum_activation=0.01)
    assert floor.activation.min() >= 0.01 - 1e-9
    assert np.abs(floor.moment_error).max() < 1e-3
    # the least-squares activations are cheaper than the ones that made the moments
    assert np.sum(res.activation ** 2) < np.sum(np.clip(act, 0.01, 1) ** 2)
    # periodic: first and last frame (the same instant) agree
    assert np.abs(res.activation[0] - res.activation[-1]).max() < 1e-6
    assert list(res.table().columns[-2:]) == ["q1_reserve", "q2_reserve"]


def test_elastic_so_states_agree_with_the_integrator_on_its_activations(unique_case):
    t, p, lmt, vmt, _, arms, _, _, res = unique_case
    # the NumPy integrator (BDF2 on the fibre length, 20 substeps) on the NLP's activations
    again = muscle.elastic_tendon_states(t, res.activation, lmt, p, muscle_tendon_velocity=vmt,
                                         substeps=20)
    # the NLP's frame scheme is second order in the frame step: at 101 frames its states
    # are 5.8e-5 (fibre length) and 0.36 N (tendon force, peak 1250 N) from the finely
    # integrated ones; at 51 frames four times that
    assert np.abs(again.normalized_fiber_length - res.normalized_fiber_length).max() < 2e-4
    assert np.abs(again.tendon_force - res.tendon_force).max() < 1.0
    assert np.abs(again.fiber_velocity - res.fiber_velocity).max() < 1e-3
    coarse = _elastic_problem(2, n_frames=51)
    c_states, c_moments = _measured(*coarse)
    t51, p51, lmt51, vmt51, _, arms51 = coarse
    c_res = so.elastic_static_optimization(t51, lmt51, vmt51, arms51, c_moments, p51)
    c_again = muscle.elastic_tendon_states(t51, c_res.activation, lmt51, p51,
                                           muscle_tendon_velocity=vmt51, substeps=40)
    ratio = (np.abs(c_again.tendon_force - c_res.tendon_force).max()
             / np.abs(again.tendon_force - res.tendon_force).max())
    assert 3.0 < ratio < 5.0


def test_stiff_tendon_elastic_so_equals_rigid_so(cycle):
    lengths, speeds, arms, moments, generic = cycle
    calibrated = so.read_osimx_parameters(OSIMX, generic)
    t = lengths.index.to_numpy()
    t = np.linspace(t[0], t[-1], len(t))  # the file's times, rounded to uniform steps
    rigid = so.static_optimization(t, lengths.to_numpy(), speeds, arms, moments, calibrated,
                                   COORDS)
    stiff = so.elastic_static_optimization(t, lengths.to_numpy(), speeds, arms, moments,
                                           calibrated, COORDS, tendon_strain=1e-6)
    # strain 1e-6 at F_max: the tendon stretches ~1e-6 l_Ts, the fibres move by ~1e-5
    # l_opt; measured 2.5e-6 in activation and 8e-3 N in force (both grow linearly with
    # the strain: 2.5e-4 and 0.73 N at 1e-4)
    assert np.abs(stiff.activation - rigid.activation).max() < 1e-5
    assert np.abs(stiff.muscle_force - rigid.muscle_force).max() < 0.02
    assert np.abs(stiff.moment_error).max() < 1e-3
    # the compliant tendon (4.9 %) needs other activations for the same moments
    compliant = so.elastic_static_optimization(t, lengths.to_numpy(), speeds, arms, moments,
                                               calibrated, COORDS)
    assert np.abs(compliant.moment_error).max() < 1e-3
    assert np.abs(compliant.activation - rigid.activation).max() > 0.01


def test_elastic_so_bad_input(unique_case, tmp_path, caplog):
    t, p, lmt, vmt, act, arms, states, moments, res = unique_case
    bad = lmt.copy()
    bad[7, 1] = np.nan
    with pytest.raises(DataError, match=r"frame 7, muscle 'm1'"):
        so.elastic_static_optimization(t, bad, vmt, arms, moments, p)
    with pytest.raises(DataError, match="shapes disagree"):
        so.elastic_static_optimization(t, lmt, vmt[:-1], arms, moments, p)
    uneven = t.copy()
    uneven[5] += 1e-3
    with pytest.raises(DataError, match="uniformly spaced"):
        so.elastic_static_optimization(uneven, lmt, vmt, arms, moments, p)
    short = lmt.copy()
    short[3, 0] = 0.9 * p.tendon_slack_length[0]
    with pytest.raises(DataError, match="'m0', frame 3"):
        so.elastic_static_optimization(t, short, vmt, arms, moments, p)
    with pytest.raises(SolverError, match="Maximum_Iterations_Exceeded"):
        so.elastic_static_optimization(t, lmt, vmt, arms, moments, p, max_iterations=1)
    logger = logging.getLogger("nmsm.test_elastic_so")
    with caplog.at_level(logging.INFO, logger="nmsm.test_elastic_so"):
        so.elastic_static_optimization(t, lmt, vmt, arms, moments, p, logger=logger)
    assert "IPOPT Solve_Succeeded" in caplog.text
    folder = res.save(tmp_path / "eso")
    states_file = io.read_storage(folder / "fiber_states.sto")
    assert states_file["m0_normalized_fiber_length"].to_numpy() == pytest.approx(
        res.normalized_fiber_length[:, 0], rel=1e-7)
    assert so.StaticOptimizationResult.load(folder).muscle_force == pytest.approx(
        res.muscle_force, rel=1e-7)


def test_casadi_tendon_curve_matches_numpy():
    import casadi as ca

    x = ca.SX.sym("x")
    lengths = np.array([0.995, 1.0, 1.02, 1.049])
    f = ca.Function("f", [x], [muscle.tendon_force_length(x)])
    assert np.asarray(f(lengths.reshape(-1, 1).T)).ravel() == pytest.approx(
        muscle.tendon_force_length(lengths), rel=1e-14)
    assert muscle.tendon_force_length(1.049) == pytest.approx(1.0, rel=1e-12)
    y = ca.Function("y", [x], [muscle.tendon_length_from_force(x, 0.03)])
    forces = np.array([-0.1, 0.0, 0.5, 1.0])
    assert np.asarray(y(forces.reshape(1, -1))).ravel() == pytest.approx(
        muscle.tendon_length_from_force(forces, 0.03), rel=1e-14)


# ------------------------------------------------------ energy-minimizing static optimization
def _metabolic(p, mass=None):
    from nmsm import metabolics as M

    return M.MetabolicParameters.from_muscles(p.names, p.max_isometric_force,
                                              p.optimal_fiber_length, p.max_contraction_velocity) \
        if mass is None else M.MetabolicParameters(
            p.names, p.max_isometric_force, p.optimal_fiber_length, p.max_contraction_velocity,
            mass, np.array([0.8, 0.3]))


@pytest.fixture(scope="module")
def energy_cycle(cycle):
    """Every 10th frame of the 9-muscle cycle, calibrated (reference MTP) parameters."""
    lengths, speeds, arms, moments, generic = cycle
    calibrated = so.read_osimx_parameters(OSIMX, generic)
    frames = slice(0, None, 10)
    data = (lengths.index.to_numpy()[frames], lengths.to_numpy()[frames], speeds[frames],
            arms[frames], moments[frames])
    qp = so.static_optimization(*data, calibrated, COORDS)
    return data, calibrated, _metabolic(calibrated), qp


@pytest.mark.parametrize("model", ["U03", "U10", "B04"])
def test_energy_so_reproduces_moments_and_beats_the_qp(energy_cycle, model, caplog):
    from nmsm import metabolics as M

    data, calibrated, mp, qp = energy_cycle
    t, lmt, vmt, arms, moments = data
    assert np.abs(qp.reserve_moment).max() < 1e-3  # the QP needs no reserves here
    with caplog.at_level(logging.INFO):
        res = so.energy_static_optimization(*data, calibrated, mp, model, COORDS,
                                            logger=logging.getLogger("test_energy_so"))
    assert res.solver_status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert "energy static optimization" in caplog.text and len(res.starts) == 3
    # (a) the muscles alone reproduce inverse dynamics; moments are those of the muscle model
    assert np.abs(res.moment_error).max() < 1e-6
    assert np.all((res.activation >= 0) & (res.activation <= 1))
    forces = muscle.muscle_tendon_force(res.activation, lmt, vmt, calibrated)
    assert muscle.muscle_moments(forces, arms) == pytest.approx(res.muscle_moment, abs=1e-9)

    # (b) the exact model's energy is lower on these activations than on the QP's
    def exact(act):
        rates = M.MODELS[model](M.rigid_tendon_state(act, act, lmt, vmt, calibrated), mp)
        return rates.per_muscle, M.metabolic_cost(t, rates.per_muscle.sum(axis=1))

    exact_rate, exact_energy = exact(res.activation)
    _, qp_energy = exact(qp.activation)
    assert exact_energy < 0.95 * qp_energy  # at least 5 % cheaper (measured 12-33 %)
    # the smooth objective it minimized is within 1 % of the exact model (cycle energy;
    # measured 0.5-0.7 %: the minimum sits where the smoothing is cheapest, near the
    # switches) and within 2 W per muscle at every frame (measured 0.4-1.1 W)
    assert res.energy == pytest.approx(exact_energy, rel=1e-2)
    assert np.abs(res.energy_rate - exact_rate).max() < 2.0
    # a different start cannot do better than the kept solution
    other = so.energy_static_optimization(*data, calibrated, mp, model, COORDS,
                                          initial=np.full(lmt.shape, 0.3))
    assert res.objective <= other.objective + 1e-9


def _two_muscle_frame():
    p = muscle.MuscleParameters(["m0", "m1"], np.array([1500.0, 800.0]), np.full(2, 0.1),
                                np.full(2, 0.2), np.zeros(2))
    lmt, vmt = np.array([[0.3, 0.31]]), np.array([[-0.15, -0.05]])  # both shortening
    arms = np.array([[[0.05], [0.04]]])
    return p, lmt, vmt, arms, _metabolic(p, mass=np.array([0.5, 0.15]))


@pytest.mark.parametrize("model,target", [("U10", 20.0), ("U10", 40.0), ("B04", 20.0)])
def test_energy_so_finds_the_minimum_of_a_scan_of_the_feasible_line(model, target):
    from nmsm import metabolics as M

    p, lmt, vmt, arms, mp = _two_muscle_frame()
    res = so.energy_static_optimization([0.0], lmt, vmt, arms, [[target]], p, mp, model)
    # oracle: a_2 = (M - b - A_1 a_1) / A_2 on the segment where both are in [0, 1];
    # the objective (without reserve) on 200001 points of that segment
    a_map, b = so.moment_model(lmt, vmt, arms, p)
    (a1_coef, a2_coef), rhs = a_map[0, 0], target - b[0, 0]
    a1 = np.linspace(max(0.0, (rhs - a2_coef) / a1_coef), min(1.0, rhs / a1_coef), 200001)
    a2 = (rhs - a1_coef * a1) / a2_coef
    st = M.rigid_tendon_state(np.ones((1, 2)), np.ones((1, 2)), lmt, vmt, p)
    fixed = [x[0] for x in (st.normalized_fiber_length, st.fiber_velocity, st.active_fiber_force,
                            st.passive_fiber_force, st.active_force_length_multiplier)]
    objective = 1e-4 * (a1 ** 2 + a2 ** 2)
    for i, a in enumerate((a1, a2)):
        one = M.MetabolicParameters([f"m{i}"], mp.max_isometric_force[i], 0.1, 10.0, mp.mass[i],
                                    mp.slow_twitch_fraction[i])
        objective = objective + so.rigid_tendon_energy_rate(
            model, a, *[f[i] for f in fixed], one) / res.energy_scale
    k = np.argmin(objective)
    inner = (objective[1:-1] < objective[:-2]) & (objective[1:-1] < objective[2:])
    minima = int(inner.sum() + (objective[0] < objective[1]) + (objective[-1] < objective[-2]))
    # non-convex: U10 at 20 N m has a second local minimum (muscle 1 nearly off, a_2 ~ 2e-4,
    # a basin narrower than IPOPT's push of the start into the interior); the result is
    # the global one
    assert minima == {("U10", 20.0): 2, ("U10", 40.0): 2, ("B04", 20.0): 1}[model, target]
    assert res.activation[0] == pytest.approx([a1[k], a2[k]], abs=2e-5)
    # the reserve (~1e-6 N m) lowers the optimum by less than 1e-6
    assert objective[k] - 1e-6 < res.objective <= objective[k] + 1e-9
    assert abs(res.reserve_moment[0, 0]) < 1e-4


def test_energy_so_bad_input(energy_cycle):
    data, calibrated, mp, _ = energy_cycle
    t, lmt, vmt, arms, moments = data
    with pytest.raises(DataError, match="unknown energy model 'U99'"):
        so.energy_static_optimization(*data, calibrated, mp, "U99", COORDS)
    with pytest.raises(DataError, match="different muscles"):
        so.energy_static_optimization(*data, calibrated, _metabolic(calibrated.subset(
            calibrated.names[::-1])), "U10", COORDS)
    bad = moments.copy()
    bad[2, 1] = np.nan
    with pytest.raises(DataError, match="frame 2, coordinate 'knee_angle_r'"):
        so.energy_static_optimization(t, lmt, vmt, arms, bad, calibrated, mp, "U10", COORDS)
    bad_lmt = lmt.copy()
    bad_lmt[1, 3] = np.inf
    with pytest.raises(DataError, match=f"frame 1, muscle '{calibrated.names[3]}'"):
        so.energy_static_optimization(t, bad_lmt, vmt, arms, moments, calibrated, mp, "U10",
                                      COORDS)
    with pytest.raises(DataError, match="shapes disagree"):
        so.energy_static_optimization(t, lmt, vmt, arms, moments[:, :2], calibrated, mp, "U10",
                                      COORDS)
    with pytest.raises(DataError, match="initial activations 'given'"):
        so.energy_static_optimization(*data, calibrated, mp, "U10", COORDS,
                                      initial=np.zeros((2, 2)))
    with pytest.raises(DataError, match="regularization"):
        so.energy_static_optimization(*data, calibrated, mp, "U10", COORDS, regularization=-1)


def test_qpoases_prints_nothing_to_the_console():
    """qpOASES writes its copyright notice to the C-level console once per process (a
    notebook shows it as output): a fresh process must print nothing."""
    import subprocess
    import sys

    code = ("import numpy as np; from nmsm import static_optimization as so; "
            "act, res = so.solve_with_qpoases(np.array([[[1.0, 2.0]]]), np.zeros((1, 1)), "
            "np.array([[1.5]])); print('moment', round(float(act[0] @ [1.0, 2.0] + res[0, 0]), 6))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True)
    assert proc.stdout.strip() == "moment 1.5", proc.stdout
    assert "qpOASES" not in proc.stderr


def test_qpoases_prints_nothing_in_a_notebook_kernel():
    """In a Jupyter kernel ``sys.stdout`` is not fd 1, and CasADi's plugins print through
    ``sys.stdout``: a chapter's cell that calls qpOASES twice shows only its own output."""
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    code = ("import numpy as np\nfrom nmsm import static_optimization as so\n"
            "for _ in range(2):\n"
            "    act, res = so.solve_with_qpoases(np.array([[[1.0, 2.0]]]), np.zeros((1, 1)),"
            " np.array([[1.5]]))\n"
            "print('moment', round(float(act[0] @ [1.0, 2.0] + res[0, 0]), 6))")
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(code),
                                         nbformat.v4.new_code_cell("print('next cell')")])
    nbclient.NotebookClient(nb, timeout=300, kernel_name="python3").execute()
    text = "".join(o.get("text", "") for c in nb.cells for o in c.outputs)
    assert text == "moment 1.5\nnext cell\n", text
