"""Tests of muscle-tendon personalization (nmsm.mtp).

Oracles: synthetic joint moments generated from known parameters (recovered by the
calibration), the muscle functions of nmsm.muscle composed by hand, finite differences of
the CasADi residuals, OpenSim reading back the personalized model (worker process).
"""
import dataclasses
import json

import numpy as np
import pytest

from nmsm import mtp, mtp_calibration, muscle, samples
from nmsm.datasets import uf_subject_3
from nmsm.errors import DataError, ModelError, SettingsError
from nmsm.muscle import MuscleParameters

ROOT = uf_subject_3()
MODEL = ROOT / "models" / "UF_Subject_3_reduced_muscles.osim"
CHANNELS = ["GlutMaxLat", "RecFem", "BicFemLong", "BicFemShort", "VastMed", "GasMed", "Sol",
            "TibAnt"]
COORDS = ["hip_flexion_r", "knee_angle_r", "ankle_angle_r"]
MUSCLES = ["bflh_r", "bfsh_r", "gasmed_r", "glmax2_r", "iliacus_r", "recfem_r", "soleus_r",
           "tibant_r", "vasmed_r"]


@pytest.fixture(scope="module")
def sample():
    groups = mtp.read_osim_groups(MODEL)
    emg_map = mtp.emg_channel_map(groups, CHANNELS, MUSCLES)
    trial = mtp.load_trial(ROOT / "preprocessed", "gait_1", MUSCLES, COORDS)
    params = MuscleParameters.from_osim(MODEL, MUSCLES)
    return groups, emg_map, trial, params


def _tracking_only(**extra):
    terms = {k: mtp.CostTerm(False, 1.0) for k in mtp.default_cost_terms()}
    terms["inverse_dynamics_joint_moment"] = mtp.CostTerm(True, 1.0)
    return mtp.MTPOptions(cost_terms=terms, max_iterations=300, tolerance=1e-12, **extra)


def _truth(m, seed):
    rng = np.random.default_rng(seed)
    return {"electromechanical_delay": rng.uniform(0.02, 0.1, m),
            "activation_time_constant": rng.uniform(0.01, 0.03, m),
            "activation_shape_factor": rng.uniform(0.05, 0.3, m),
            "emg_scale": rng.uniform(0.2, 0.8, m),
            "optimal_fiber_length_scale": rng.uniform(0.9, 1.1, m),
            "tendon_slack_length_scale": rng.uniform(0.95, 1.05, m)}


def _subset_trial(trial, names):
    idx = [trial.muscles.index(m) for m in names]
    return dataclasses.replace(trial, muscles=list(names),
                               muscle_tendon_lengths=trial.muscle_tendon_lengths[:, idx],
                               muscle_tendon_velocities=trial.muscle_tendon_velocities[:, idx],
                               moment_arms=trial.moment_arms[:, idx])


def test_sample_groups_and_emg_mapping(sample):
    groups, emg_map, trial, _ = sample
    assert groups["HamslatActivationGroupR"] == ["bflh_r", "bfsh_r"]
    assert emg_map == {"glmax2_r": "GlutMaxLat", "recfem_r": "RecFem", "bflh_r": "BicFemLong",
                       "bfsh_r": "BicFemShort", "vasmed_r": "VastMed", "gasmed_r": "GasMed",
                       "soleus_r": "Sol", "tibant_r": "TibAnt"}
    # the EMG keeps 19 frames of margin on both sides of the 101-frame cycle
    assert trial.time.shape == (101,) and len(trial.padded_time()) == 139
    assert trial.cycle_slice() == slice(19, 120)
    assert np.allclose(trial.padded_time()[19:120], trial.time)
    with pytest.raises(ModelError, match="NoSuchChannel"):
        mtp.emg_channel_map(groups, ["NoSuchChannel"], MUSCLES)


def test_bad_inputs_are_named(sample):
    _, emg_map, trial, params = sample
    with pytest.raises(DataError, match="moment_arms"):
        dataclasses.replace(trial, moment_arms=trial.moment_arms[:, :3])
    with pytest.raises(SettingsError, match="iliacus_r"):
        mtp.personalize(trial, params, emg_map, mtp.MTPOptions(), progress=False)
    with pytest.raises(SettingsError, match="allowable_error"):
        mtp.MTPOptions(cost_terms={"emg_scale": mtp.CostTerm(True, 0.0)})
    with pytest.raises(DataError, match="IDData"):
        mtp.load_trial(ROOT / "preprocessed", "no_such_trial", MUSCLES, COORDS)


def test_model_equals_muscle_functions_and_exact_jacobian(sample):
    """evaluate_model == nmsm.muscle composed by hand; CasADi == numpy; Jacobian == FD."""
    import casadi as ca

    _, emg_map, trial, params = sample
    measured = [m for m in MUSCLES if m != "iliacus_r"]
    tr = _subset_trial(trial, measured)
    p = params.subset(measured)
    v = _truth(len(measured), 3)
    out = mtp.evaluate_model(tr, p, v, emg_map)
    # by hand: EMG -> activation on the padded frames, then the cycle
    channels = [tr.emg_channels.index(emg_map[m]) for m in measured]
    t_pad = tr.padded_time()
    emg = np.column_stack([np.interp(t_pad, tr.emg_time, tr.emg[:, j]) for j in channels])
    act = muscle.emg_to_activation(emg, t_pad, v["electromechanical_delay"],
                                   v["activation_time_constant"],
                                   v["activation_shape_factor"], v["emg_scale"])[19:120]
    lopt = p.optimal_fiber_length * v["optimal_fiber_length_scale"]
    lts = p.tendon_slack_length * v["tendon_slack_length_scale"]
    force = muscle.muscle_tendon_force(act, tr.muscle_tendon_lengths,
                                       tr.muscle_tendon_velocities, p,
                                       optimal_fiber_length=lopt, tendon_slack_length=lts)
    moments = np.einsum("nm,nmc->nc", force, tr.moment_arms)
    assert np.allclose(out["activations"], act, atol=1e-12)
    assert np.allclose(out["moments"], moments, atol=1e-9)
    # CasADi evaluation of the same point, and its Jacobian against central differences
    layout = mtp_calibration._Layout(measured, mtp.MTPOptions())
    x = ca.SX.sym("x", layout.n)
    vals, w = layout.values(x)
    sym = mtp.evaluate_model(tr, p, vals, emg_map, w)
    f = ca.Function("f", [x], [ca.vec(sym["moments"])])
    x0 = np.array([(v[e[0]][e[1][0]] - e[2]) / (e[3] - e[2]) for e in layout.entries])
    assert np.allclose(np.asarray(f(x0)).reshape(moments.shape, order="F"), moments, atol=1e-9)
    jac = np.asarray(ca.Function("j", [x], [ca.jacobian(f(x), x)])(x0))
    h = 1e-6
    for j in (0, 9, 17, 26, 35, 44):  # one entry of each variable
        e = np.zeros(layout.n)
        e[j] = h
        fd = (np.asarray(f(x0 + e)) - np.asarray(f(x0 - e))).ravel() / (2 * h)
        assert np.allclose(jac[:, j], fd, rtol=1e-4, atol=1e-4 * np.abs(fd).max())


def test_synthetic_recovery_all_parameters(sample):
    """Noise-free moments from known parameters of the 8 EMG-driven muscles: all 48
    parameters are recovered (well inside 5 %) from the default initial guess."""
    _, emg_map, trial, params = sample
    measured = [m for m in MUSCLES if m != "iliacus_r"]
    tr = _subset_trial(trial, measured)
    p = params.subset(measured)
    truth = _truth(len(measured), 1)
    moments = np.asarray(mtp.evaluate_model(tr, p, truth, emg_map)["moments"])
    synthetic = dataclasses.replace(tr, joint_moments=moments)
    result = mtp.personalize(synthetic, p, emg_map, _tracking_only(), progress=False)
    assert max(result.rmse.values()) < 1e-4
    assert max(result.initial_rmse.values()) > 5.0  # the start is far from the answer
    for name in mtp.VARIABLES:
        rel = np.abs(result.parameters[name] / truth[name] - 1)
        assert rel.max() < 0.01, (name, rel)


def test_synthetic_recovery_with_synergy_extrapolation(sample):
    """Iliacus driven by known weights of the synergy excitations of the measured EMG (hip
    and knee muscles): the weights and every parameter are recovered."""
    _, emg_map, trial, params = sample
    names = ["bflh_r", "iliacus_r", "recfem_r", "vasmed_r", "gasmed_r"]
    tr = _subset_trial(trial, names)
    p = params.subset(names)
    truth = _truth(len(names), 2)
    i = names.index("iliacus_r")
    truth["emg_scale"][i] = 1.0
    _, measured = mtp_calibration._padded_emg(tr, emg_map)
    commands, vaf = mtp.synergy_excitations(measured, 2)
    assert measured.shape == (139, 4) and vaf > 0.8
    w_true = np.array([0.3, 0.7])
    weights = {"extrapolation": {i: dict(enumerate(w_true))}}
    moments = np.asarray(mtp.evaluate_model(tr, p, truth, emg_map, weights,
                                            commands)["moments"])
    synthetic = dataclasses.replace(tr, joint_moments=moments)
    options = _tracking_only(synergy_muscles=["iliacus_r"], n_synergies=2)
    result = mtp.personalize(synthetic, p, emg_map, options, progress=False)
    assert max(result.rmse.values()) < 1e-3
    assert np.allclose(result.synergy_weights["extrapolation"]["iliacus_r"], w_true, rtol=0.05)
    for name in mtp.VARIABLES:
        rel = np.abs(result.parameters[name] / truth[name] - 1)
        assert rel.max() < 0.05, (name, rel)


def test_checkpoint_resumes_an_unfinished_calibration(sample, tmp_path):
    from nmsm.runtime import Checkpoint

    _, emg_map, trial, params = sample
    measured = ["bflh_r", "recfem_r", "vasmed_r", "gasmed_r", "soleus_r", "tibant_r"]
    tr = _subset_trial(trial, measured)
    p = params.subset(measured)
    truth = _truth(len(measured), 5)
    synthetic = dataclasses.replace(tr, joint_moments=np.asarray(
        mtp.evaluate_model(tr, p, truth, emg_map)["moments"]))
    checkpoint = Checkpoint(tmp_path, "mtp")
    short = mtp.personalize(synthetic, p, emg_map, dataclasses.replace(_tracking_only(),
                          max_iterations=8), checkpoint=checkpoint, progress=False)
    saved = checkpoint.load()
    assert saved is not None and saved[1]["cost"] == pytest.approx(short.cost)
    resumed = mtp.personalize(synthetic, p, emg_map, _tracking_only(), checkpoint=checkpoint,
                            progress=False)
    assert checkpoint.load() is None  # converged: the checkpoint is cleared
    # the second run started where the first stopped
    assert resumed.settings["resumed_from_checkpoint"]
    assert resumed.settings["start_cost"] == pytest.approx(short.cost, rel=1e-9)
    assert max(resumed.rmse.values()) < 1e-3 < max(short.rmse.values())


def test_length_initialization_fits_synthetic_passive_moments(sample):
    """Passive moments made by known length scale factors are reproduced."""
    _, _, trial, params = sample
    passive = mtp.load_passive_trials(ROOT / "passive_moments", MUSCLES, COORDS)
    assert len(passive) == 12 and passive[0].joint_moments.shape == (101, 3)
    rng = np.random.default_rng(4)
    s_lopt, s_lts = rng.uniform(1.1, 1.4, 9), rng.uniform(0.9, 1.05, 9)
    synthetic = [dataclasses.replace(p, joint_moments=mtp.passive_moments(
        p, params, params.optimal_fiber_length * s_lopt, params.tendon_slack_length * s_lts))
        for p in passive]
    result = mtp.initialize_lengths(trial, synthetic, params, allowable_optimal_fiber_length=1e3,
                                    allowable_tendon_slack_length=1e3,
                                    allowable_fiber_length=1e3)
    assert result.passive_rmse_before > 10.0
    assert result.passive_rmse_after < 0.05


def test_calibration_outputs_and_personalized_model(sample, tmp_path):
    """A short calibration of the sample; files written, read back, and the personalized
    .osim holds the calibrated lengths when OpenSim loads it."""
    from nmsm.io import read_storage
    from nmsm.opensim_bridge import call

    _, emg_map, trial, params = sample
    options = mtp.MTPOptions(synergy_muscles=["iliacus_r"], max_iterations=4)
    result = mtp.personalize(trial, params, emg_map, options, progress=False)
    assert result.evaluations <= 4 + 1
    assert sum(result.rmse.values()) < sum(result.initial_rmse.values())
    # the reported moments are the muscles' moments: recompute from the saved parameters
    forces = muscle.muscle_tendon_force(result.activations, trial.muscle_tendon_lengths,
                                        trial.muscle_tendon_velocities,
                                        result.muscle_parameters(params))
    assert np.allclose(np.einsum("nm,nmc->nc", forces, trial.moment_arms),
                       result.model_moments, atol=1e-8)
    folder = result.save(tmp_path / "mtp", MODEL)
    loaded = mtp.MTPResult.load(folder)
    assert np.allclose(loaded.model_moments, result.model_moments, atol=1e-6)
    assert np.allclose(loaded.activations, result.activations, atol=1e-8)
    for k in ("optimal_fiber_length", "tendon_slack_length", "emg_scale"):
        assert np.allclose(loaded.parameters[k], result.parameters[k])
    table = read_storage(folder / "normalized_fiber_lengths.sto")
    assert list(table.columns) == MUSCLES and len(table) == 101
    # result.json names the phase; a folder written before it (personalization.json) loads
    meta = json.loads((folder / "result.json").read_text())
    assert meta["phase"] == "mtp" and meta["muscles"] == MUSCLES
    legacy = {k: v for k, v in meta.items() if k not in ("phase", "version", "nmsm")}
    (folder / "personalization.json").write_text(json.dumps(legacy))
    (folder / "result.json").unlink()
    old = mtp.MTPResult.load(folder)
    assert np.array_equal(old.model_moments, loaded.model_moments)
    with pytest.raises(DataError, match="MTP result"):
        mtp.MTPResult.load(tmp_path / "nothing")
    read = call("mtp.muscle_parameters",
                str(folder / "UF_Subject_3_reduced_muscles_mtp.osim"), MUSCLES)
    for i, name in enumerate(MUSCLES):
        assert read[name]["optimal_fiber_length"] == pytest.approx(
            result.parameters["optimal_fiber_length"][i], rel=1e-12)
        assert read[name]["tendon_slack_length"] == pytest.approx(
            result.parameters["tendon_slack_length"][i], rel=1e-12)


def test_run_settings_rejects_unknown_group(tmp_path):
    from nmsm.settings import load_settings

    path = tmp_path / "mtp.toml"
    path.write_text(f'model_file = "{MODEL}"\ndata_directory = "{ROOT / "preprocessed"}"\n'
                    'emg_channels = ["RecFem"]\nmissing_emg_groups = ["NoSuchGroup"]\n'
                    'initialize_lengths = false\n')
    settings = load_settings(path, mtp.SETTINGS_TEMPLATE)
    with pytest.raises(SettingsError, match="NoSuchGroup"):
        mtp.run_settings(settings, path)


def test_whole_leg_channel_map_and_setup():
    """The hand-written whole-leg EMG mapping covers every right-leg muscle of
    UF_Subject_3_Scaled.osim exactly once (EMG or synergies), names only channels of the
    EMG file, and the setup carries a surrogate's geometry onto the trial (oracle: a
    surrogate fitted to lengths linear in the coordinates, moment arms known constants)."""
    from nmsm.io import read_storage
    from nmsm.surrogate import fit_from_samples

    model = ROOT / "models" / "UF_Subject_3_Scaled.osim"
    groups = mtp.read_osim_groups(model)
    right = groups["right_leg"]
    channels = list(mtp.read_table(ROOT / "preprocessed" / "EMGData" / "gait_1.sto").columns)
    synergy = [m for g in samples.WHOLE_LEG_MISSING_GROUPS for m in groups[g]]
    emg_map = mtp.check_channel_map(samples.WHOLE_LEG_CHANNEL_MUSCLES, channels, right, synergy)
    assert len(right) == 43 and len(channels) == 28
    assert len(emg_map) == 35 and len(set(emg_map.values())) == 22 and len(synergy) == 8
    assert not set(emg_map) & set(synergy) and set(emg_map) | set(synergy) == set(right)
    assert set(channels) - set(emg_map.values()) == set(samples.WHOLE_LEG_UNUSED_CHANNELS)
    # every "measured" group of the model is driven by channels, every "missing" one is not
    for name, members in groups.items():
        if name.endswith("MeasuredEMGChannelGroupR"):
            assert all(m in emg_map for m in members), name
    with pytest.raises(DataError, match="GlutMin"):
        mtp.check_channel_map({"GlutMin": ["glmin1_r"]}, channels, right)
    with pytest.raises(ModelError, match="glmin9_r"):
        mtp.check_channel_map({"GlutMed": ["glmin9_r"]}, channels, right)
    with pytest.raises(ModelError, match="glmin1_r"):
        mtp.check_channel_map({"GlutMed": ["glmin1_r"], "GlutMaxMed": ["glmin1_r"]},
                              channels, right)
    with pytest.raises(ModelError, match="iliacus_r"):
        mtp.check_channel_map({"Iliopsoas": ["iliacus_r"]}, channels, right, synergy)

    coords = list(samples.WHOLE_LEG_COORDINATES)
    ik = read_storage(ROOT / "preprocessed" / "IKData" / "gait_1.sto", model=str(model),
                      to_radians=True)
    rng = np.random.default_rng(7)
    arms = rng.uniform(-0.05, 0.05, (43, 6))
    rest = rng.uniform(0.1, 0.5, 43)
    poses = rng.uniform(-1.0, 1.0, (80, 6))
    sur = fit_from_samples(poses, rest - poses @ arms.T, np.broadcast_to(arms, (80, 43, 6)),
                           right, coords, [coords] * 43, max_degree=1)
    setup = samples.whole_leg_setup(model, ROOT / "preprocessed", sur, ik)
    trial = setup.trial
    assert trial.muscles == right and trial.coordinates == coords
    assert setup.emg_map == emg_map and sorted(setup.options.synergy_muscles) == sorted(synergy)
    assert np.allclose(trial.moment_arms, arms[None], atol=1e-10)
    q = mtp._on_time(ik, trial.time, "ik")[coords].to_numpy()
    assert np.allclose(trial.muscle_tendon_lengths, rest - q @ arms.T, atol=1e-10)
    assert trial.joint_moments.shape == (101, 6) and len(trial.emg_channels) == 28
    with pytest.raises(SettingsError, match="tfl_r"):
        samples.whole_leg_setup(model, ROOT / "preprocessed", sur, ik,
                            channel_muscles={k: v for k, v in samples.WHOLE_LEG_CHANNEL_MUSCLES.items()
                                             if k != "TenFascLat"})


def test_sample_reference_setup_meets_the_reference_with_non_negative_excitations():
    """The 9-muscle sample with the reference's set-up (MTPSettingsV1: iliacus by synergy
    extrapolation + residual synergy excitations): joint-moment RMSE at or below the
    reference's 6.3 / 6.8 / 7.3 N m, and no synergy-built excitation below zero (the
    negative-excitation term; without it tibialis anterior reaches -0.2)."""
    ref = ROOT / "reference_results" / "mtp"
    setup = mtp.setup_from_reference(ref / "MTPSettingsV1.xml", MODEL, ROOT / "preprocessed",
                                     ROOT / "passive_moments")
    lengths = mtp.initialize_lengths(setup.trial, setup.passive_trials, setup.params)
    result = mtp.personalize(setup.trial, setup.params, setup.emg_map, setup.options,
                           setup.passive_trials, lengths, progress=False)
    targets = {"hip_flexion_r": 6.3, "knee_angle_r": 6.8, "ankle_angle_r": 7.3}
    for coordinate, target in targets.items():
        assert result.rmse[coordinate] <= target, (coordinate, result.rmse[coordinate])
    assert np.min(result.excitations) > -2e-3
    assert np.min(result.activations) > -5e-3


def test_old_names_stay_importable():
    """The names moved to nmsm.mtp_data / mtp_calibration / samples / reference_files."""
    from nmsm import mtp_data, reference_files

    assert mtp.calibrate is mtp.personalize and mtp.Trial is mtp.MTPTrial is mtp_data.MTPTrial
    assert mtp.whole_leg_setup is samples.whole_leg_setup
    assert mtp.WHOLE_LEG_CHANNEL_MUSCLES is samples.WHOLE_LEG_CHANNEL_MUSCLES
    assert mtp.read_reference_settings is reference_files.read_reference_settings
    assert mtp.read_reference_results is reference_files.read_reference_results
    with pytest.raises(AttributeError):
        mtp.no_such_name  # noqa: B018


def test_the_calibration_splits_its_time(sample):
    """settings["seconds"]: build + solver + results is the call's wall time (within 10 %:
    freeing the CasADi graphs on return is not counted); the residual and Jacobian
    evaluations are inside the solver's time; at most one Jacobian per evaluation."""
    import time

    _, emg_map, trial, params = sample
    measured = [m for m in MUSCLES if m != "iliacus_r"][:3]
    tr = _subset_trial(trial, measured)
    p = params.subset(measured)
    moments = np.asarray(mtp.evaluate_model(tr, p, _truth(len(measured), 2), emg_map)["moments"])
    synthetic = dataclasses.replace(tr, joint_moments=moments)
    t0 = time.perf_counter()
    options = dataclasses.replace(_tracking_only(), max_iterations=20)
    result = mtp.personalize(synthetic, p, emg_map, options, progress=False)
    total = time.perf_counter() - t0
    s = result.settings["seconds"]
    assert s["solver"] == result.wall_time
    assert s["build"] > 0 and s["results"] > 0
    assert s["build"] + s["solver"] + s["results"] == pytest.approx(total, rel=0.1)
    assert 0 < s["residual_evaluations"] + s["jacobian_evaluations"] <= s["solver"]
    assert 1 <= s["jacobians"] <= result.evaluations
