"""The sample subject's set-ups of MTP and NCP (``UF_Subject_3``,
:func:`nmsm.datasets.uf_subject_3`).

- :func:`sample_data`: NCP inputs from the reference pipeline's results (9 muscles);
- :func:`sample_mtp`: nmsm's MTP with the reference's ``MTPSettingsV1.xml`` (chapter 3);
- :func:`sample_chain`: :func:`sample_mtp`, then its output as NCP inputs;
- :func:`whole_leg_setup` and the ``WHOLE_LEG_*`` constants: the EMG-driven calibration of the
  whole right leg of ``UF_Subject_3_Scaled.osim`` (43 muscles, 6 coordinates);
- treatment optimization: the measured gait cycle (:func:`load_sample_gait_data`),
  personalized spring grids of both feet (:func:`sample_foot_contact`) and synergy-driven
  right-leg muscles (:func:`sample_muscle_actuation`); the expensive ones are cached by
  :mod:`nmsm.cache`.

These build problems from the sample files; the phases themselves are :mod:`nmsm.mtp`,
:mod:`nmsm.ncp` and :mod:`nmsm.ocp` (which serves its three under their old names too).
"""
from __future__ import annotations

from pathlib import Path

import pandas as pd

from . import io, mtp
from .cache import cached
from .datasets import uf_subject_3
from .errors import DataError, ModelError, SettingsError
from .io import read_storage, read_table
from .muscle import MuscleParameters
from .ncp_data import NCPData, data_from_mtp, load_ncp_data
from .ocp.data import load_gait_data
from .ocp.muscles import MuscleActuation
from .ocp.torque_model import TorqueDrivenModel


# ================================================================== NCP and the MTP -> NCP chain

def sample_data(source: str = "reference_ncp") -> NCPData:
    """The sample subject's right-leg problem (9 muscles, hip/knee/ankle flexion, gait_1).

    ``source="reference_ncp"``: the activations the reference pipeline's NCP tracked and
    the muscle parameters it used (``reference_results/ncp/NCPResultsV1``: its
    ``combinedActivations`` and ``.osimx``, the output of an MTP run). ``"reference_mtp"``:
    the published MTP results ``reference_results/mtp/MTPResultsV2`` (activations and
    ``.osimx``).
    """
    root = uf_subject_3()
    ncp_ref = root / "reference_results" / "ncp" / "NCPResultsV1"
    mtp_ref = root / "reference_results" / "mtp" / "MTPResultsV2"
    if source == "reference_ncp":
        acts = ncp_ref / "gait_1_combinedActivations.sto"
        params = ncp_ref / "UF_Subject_3_reduced_muscles_mtp_ncp.osimx"
    elif source == "reference_mtp":
        acts = mtp_ref / "muscleActivations" / "gait_1_muscleActivations.sto"
        params = mtp_ref / "UF_Subject_3_reduced_muscles_mtp.osimx"
    else:
        raise SettingsError(f"unknown sample source '{source}' "
                            "(use reference_ncp or reference_mtp)")
    return load_ncp_data(
        root / "models" / "UF_Subject_3_reduced_muscles.osim", acts,
        root / "preprocessed" / "IDData" / "gait_1.sto",
        root / "preprocessed" / "MAData" / "gait_1", "gait_1",
        ["hip_flexion_r", "knee_angle_r", "ankle_angle_r"], muscle_parameters=params)


def sample_mtp(residual_excitations: bool = True):
    """Run nmsm's MTP on the sample subject, the set-up of chapter 3: 9 muscles of
    ``UF_Subject_3_reduced_muscles.osim``, hip/knee/ankle flexion of gait_1, groups and
    synergy extrapolation of the reference's ``MTPSettingsV1.xml``, passive-moment length
    initialization, nmsm's default cost terms (about 5 s).

    Returns ``(result, setup)`` (:class:`nmsm.mtp.MTPResult`, :class:`nmsm.mtp.Setup`).
    ``residual_excitations=False``: synergy excitations only for the muscle without EMG.
    """
    root = uf_subject_3()
    setup = mtp.setup_from_reference(
        root / "reference_results" / "mtp" / "MTPSettingsV1.xml",
        root / "models" / "UF_Subject_3_reduced_muscles.osim", root / "preprocessed",
        root / "passive_moments", residual_excitations=residual_excitations)
    lengths = mtp.initialize_lengths(setup.trial, setup.passive_trials, setup.params)
    result = mtp.personalize(setup.trial, setup.params, setup.emg_map, setup.options,
                           setup.passive_trials, lengths, progress=False)
    return result, setup


def sample_chain(residual_excitations: bool = True):
    """The pipeline's chain on the sample subject: :func:`sample_mtp`, then its activations
    and calibrated parameters as NCP inputs. Returns ``(ncp_data, mtp_result)``."""
    result, setup = sample_mtp(residual_excitations)
    return data_from_mtp(result, setup.trial, setup.params), result


# ================================================================== whole right leg
#: Coordinates of the whole-right-leg problem (hip flexion/adduction/rotation, knee,
#: ankle, subtalar) of ``UF_Subject_3_Scaled.osim``.
WHOLE_LEG_COORDINATES = ("hip_flexion_r", "hip_adduction_r", "hip_rotation_r", "knee_angle_r",
                         "ankle_angle_r", "subtalar_angle_r")

#: EMG channel of ``preprocessed/EMGData`` -> right-leg muscles of ``UF_Subject_3_Scaled.osim``
#: it drives. The model has no group named like each channel (the 9-muscle model's
#: convention), so the mapping is written by hand following the model's
#: ``*MeasuredEMGChannelGroupR`` groups and anatomy:
#:
#: * one channel per muscle where the names agree (RecFem, SemiMemb, Gracilis, Sol, ...);
#: * ``AddMag`` drives the four adductor magnus bundles (one muscle in the body, split in
#:   four paths by the model);
#: * ``AddLong`` drives adductor longus, brevis and pectineus: brevis and pectineus lie
#:   under / beside adductor longus and are in its measured group, no electrode of their own;
#: * ``GlutMaxMed`` (medial, upper electrode) drives ``glmax1_r``, ``GlutMaxLat`` the two
#:   lower/lateral bundles ``glmax2_r``, ``glmax3_r``;
#: * ``GlutMed`` drives gluteus medius and gluteus minimus (1-3): minimus lies under medius,
#:   has the same action, and the model's ``GlutminMeasuredEMGChannelGroupR`` has no
#:   channel of its own;
#: * ``VastMed`` drives vastus medialis and vastus intermedius, as the model's
#:   ``VasmedMeasuredEMGChannelGroupR`` does (intermedius is deep; see the VastInt channel);
#: * ``PeroneusLong`` drives peroneus longus and brevis (``AnkleEvertorsMeasuredEMGChannelGroupR``).
WHOLE_LEG_CHANNEL_MUSCLES = {
    "AddMag": ["addmagDist_r", "addmagIsch_r", "addmagMid_r", "addmagProx_r"],
    "AddLong": ["addlong_r", "addbrev_r", "pect_r"],
    "Gracilis": ["grac_r"],
    "GlutMaxMed": ["glmax1_r"],
    "GlutMaxLat": ["glmax2_r", "glmax3_r"],
    "GlutMed": ["glmed1_r", "glmed2_r", "glmed3_r", "glmin1_r", "glmin2_r", "glmin3_r"],
    "RecFem": ["recfem_r"],
    "SemiMemb": ["semimem_r"],
    "SemiTend": ["semiten_r"],
    "BicFemLong": ["bflh_r"],
    "BicFemShort": ["bfsh_r"],
    "TenFascLat": ["tfl_r"],
    "VastMed": ["vasmed_r", "vasint_r"],
    "VastLat": ["vaslat_r"],
    "GasMed": ["gasmed_r"],
    "GasLat": ["gaslat_r"],
    "Sol": ["soleus_r"],
    "TibAnt": ["tibant_r"],
    "TibPost": ["tibpost_r"],
    "FlexDigLong": ["fdl_r"],
    "FlexHalLong": ["fhl_r"],
    "PeroneusLong": ["perlong_r", "perbrev_r"],
}

#: EMG channels of the sample trial left unused by the whole-leg problem, and why.
WHOLE_LEG_UNUSED_CHANNELS = {
    "Iliopsoas": "iliacus and psoas are in the model's HipFlexorsMissingEMGChannelGroupR "
                 "(deep muscles: a surface electrode does not see them reliably); "
                 "they are extrapolated from synergies",
    "Sartorius": "sartorius is in SartMissingEMGChannelGroupR; extrapolated",
    "ExtHalLong": "extensor hallucis longus is in ToesExtensorsMissingEMGChannelGroupR; "
                  "extrapolated",
    "ExtDigLong": "extensor digitorum longus is in ToesExtensorsMissingEMGChannelGroupR; "
                  "extrapolated",
    "VastInt": "vastus intermedius lies under rectus femoris (no surface access); the model "
               "groups it with vastus medialis (VasmedMeasuredEMGChannelGroupR), whose "
               "channel drives it",
    "RecFem2": "a second rectus femoris electrode; recfem_r is one muscle path and takes "
               "the RecFem channel (one channel per muscle)",
}

#: The model's groups of right-leg muscles without EMG (extrapolated from synergies).
WHOLE_LEG_MISSING_GROUPS = ("HipFlexorsMissingEMGChannelGroupR",
                            "HipRotatorsMissingEMGChannelGroupR",
                            "SartMissingEMGChannelGroupR",
                            "ToesExtensorsMissingEMGChannelGroupR")


def whole_leg_setup(model_path, data_dir, surrogate, kinematics=None, trial_name="gait_1",
                    channel_muscles=None, missing_groups=WHOLE_LEG_MISSING_GROUPS,
                    n_synergies=5, residual_excitations=True, max_iterations=150) -> mtp.Setup:
    """The EMG-driven calibration problem of the whole right leg of
    ``UF_Subject_3_Scaled.osim`` (the model's ``right_leg`` group: 43 muscles) over
    :data:`WHOLE_LEG_COORDINATES`.

    Geometry from ``surrogate`` (a :class:`nmsm.surrogate.MuscleSurrogate` of those
    muscles and coordinates) at ``kinematics`` (DataFrame in radians; default: the trial's
    ``IKData`` file); joint moments and EMG from ``data_dir`` (``IDData``, ``EMGData``).
    EMG mapping: ``channel_muscles`` (default :data:`WHOLE_LEG_CHANNEL_MUSCLES`, checked by
    :func:`check_channel_map`); the muscles of ``missing_groups`` are extrapolated from
    ``n_synergies`` synergies; the model's ``*ActivationGroupR`` and
    ``*NormalizedFiberLengthGroupR`` groups feed the similarity terms. No passive trials
    (the published passive moments cover only the 9-muscle model), so no length
    initialization.
    """
    model_path, data_dir = Path(model_path), Path(data_dir)
    groups = mtp.read_osim_groups(model_path)
    if "right_leg" not in groups:
        raise ModelError(f"{model_path}: no 'right_leg' muscle group")
    muscles = list(groups["right_leg"])
    synergy_muscles = list(dict.fromkeys(
        m for g in mtp.select_groups(groups, missing_groups, str(model_path),
                                     "missing_groups").values() for m in g))
    emg_path = data_dir / "EMGData" / f"{trial_name}.sto"
    emg_channels = list(read_table(emg_path).columns)
    emg_map = mtp.check_channel_map(WHOLE_LEG_CHANNEL_MUSCLES if channel_muscles is None
                                else channel_muscles, emg_channels, muscles, synergy_muscles,
                                source=str(emg_path))
    unassigned = [m for m in muscles if m not in emg_map and m not in synergy_muscles]
    if unassigned:
        raise SettingsError(f"{model_path}: right-leg muscle(s) {', '.join(unassigned)} have "
                            "neither an EMG channel nor synergy extrapolation")
    missing_sur = [m for m in muscles if m not in surrogate.muscle_names]
    missing_sur += [c for c in WHOLE_LEG_COORDINATES if c not in surrogate.coordinate_names]
    if missing_sur:
        raise SettingsError(f"the surrogate lacks {', '.join(missing_sur)} (needs the "
                            f"right_leg muscles and {', '.join(WHOLE_LEG_COORDINATES)})")
    if kinematics is None:
        kinematics = read_storage(data_dir / "IKData" / f"{trial_name}.sto",
                                  model=str(model_path), to_radians=True)
    trial = mtp.trial_from_surrogate(data_dir, trial_name, muscles,
                                            list(WHOLE_LEG_COORDINATES), surrogate, kinematics)
    options = mtp.MTPOptions(
        synergy_muscles=synergy_muscles, n_synergies=n_synergies,
        residual_excitations=residual_excitations, max_iterations=max_iterations,
        activation_groups={k: v for k, v in groups.items() if k.endswith("ActivationGroupR")},
        fiber_length_groups={k: v for k, v in groups.items()
                             if k.endswith("NormalizedFiberLengthGroupR")})
    return mtp.Setup(trial, MuscleParameters.from_osim(model_path, muscles), emg_map, options, [],
                 groups)


def sample_whole_leg(n_samples=500, max_degree=5, max_iterations=150,
                     residual_excitations=False):
    """The sample subject's whole right leg calibrated: a surrogate of its 43 muscles over
    :data:`WHOLE_LEG_COORDINATES` fitted on ``n_samples`` OpenSim poses (polynomial degree
    up to ``max_degree``), :func:`whole_leg_setup` on gait_1 and its EMG-driven
    calibration (:func:`nmsm.mtp.personalize`). Returns (surrogate, setup, MTP result);
    kept in :mod:`nmsm.cache` (chapters 8 and 8A compute it once)."""
    root = uf_subject_3()
    return cached("sample_whole_leg",
                  {"n_samples": int(n_samples), "max_degree": int(max_degree),
                   "max_iterations": int(max_iterations),
                   "residual_excitations": bool(residual_excitations)},
                  lambda: _sample_whole_leg(root, n_samples, max_degree, max_iterations,
                                            residual_excitations), files=[root])


def _sample_whole_leg(root, n_samples, max_degree, max_iterations, residual_excitations):
    from .surrogate import fit_surrogate

    model = root / "models" / "UF_Subject_3_Scaled.osim"
    kinematics = read_storage(root / "preprocessed" / "IKData" / "gait_1.sto",
                              model=str(model), to_radians=True)
    muscles = mtp.read_osim_groups(model)["right_leg"]
    surrogate = fit_surrogate(model, muscles, list(WHOLE_LEG_COORDINATES), kinematics,
                              n_samples=n_samples, max_degree=max_degree, show_progress=False)
    setup = whole_leg_setup(model, root / "preprocessed", surrogate, kinematics,
                            max_iterations=max_iterations,
                            residual_excitations=residual_excitations)
    return surrogate, setup, mtp.personalize(setup.trial, setup.params, setup.emg_map,
                                             setup.options, progress=False)


# ================================================================== treatment optimization

def load_sample_gait_data():
    """The shipped sample cycle (gait_1) on the scaled full-body model: (model path, GaitData)."""
    root = uf_subject_3()
    model = root / "models" / "UF_Subject_3_Scaled.osim"
    data = load_gait_data(model, root / "preprocessed" / "IKData" / "gait_1.sto",
                          root / "preprocessed" / "GRFData" / "gait_1.sto",
                          root / "settings" / "ExternalForces.xml")
    return model, data


def sample_foot_contact(model=None, quick=True, results_dir=None, show_progress=False) -> list:
    """Personalized spring grids of both feet of the sample subject, calibrated by GCP
    (:func:`nmsm.gcp.personalize`, :func:`nmsm.gcp.sample_settings`) on ``model`` (default: the
    scaled model of :func:`load_sample_gait_data`, so the grids sit where the tracking
    puts the feet). The GCP motion is the sample IK as the tracking model sees it: locked
    coordinates at their locked values (the toe joints at -10 degrees, where IK has -28 to
    -7), coupled ones from their couplers. ``quick``: :func:`nmsm.gcp.quick_stages` (about
    20 s per foot) instead of the three default stages. ``results_dir``: the two results
    folders go to ``<results_dir>/gcp_left`` and ``gcp_right``. Returns [left GCPResult,
    right GCPResult].
    """
    root = uf_subject_3()
    model = root / "models" / "UF_Subject_3_Scaled.osim" if model is None else Path(model)
    if results_dir is not None:      # results folders are written: always computed
        return _sample_foot_contact(root, model, quick, results_dir, show_progress)
    return cached("sample_foot_contact", {"quick": bool(quick)},
                  lambda: _sample_foot_contact(root, model, quick, None, show_progress),
                  files=[root, model])


def _sample_foot_contact(root, model, quick, results_dir, show_progress) -> list:
    import tempfile

    from . import gcp

    tm = TorqueDrivenModel(model)
    ik = io.read_storage(root / "preprocessed" / "IKData" / "gait_1.sto", model=str(model),
                         to_radians=True)
    q_full = tm.full(tm.free_from_full(ik[tm.skeleton.coordinate_names].to_numpy(float)))[0]
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        motion = Path(tmp) / "gait_1_tracking_model.sto"
        io.write_storage(motion, pd.DataFrame(q_full, index=ik.index,
                                              columns=tm.skeleton.coordinate_names),
                         name="gait_1_tracking_model")
        for side in ("left", "right"):
            folder = None if results_dir is None else Path(results_dir) / f"gcp_{side}"
            settings = dict(gcp.sample_settings(side, model=model), motion=str(motion))
            out.append(gcp.personalize(settings, results_dir=folder,
                                       stages=gcp.quick_stages() if quick else None,
                                       show_progress=show_progress))
    return out


def sample_muscle_actuation(n_synergies=3, n_samples=600, max_degree=4, show_progress=False):
    """The sample subject's right leg, synergy-driven: the 9 muscles of
    ``UF_Subject_3_reduced_muscles.osim`` (skeleton = the scaled model) on hip flexion,
    knee and ankle, a polynomial surrogate in every coordinate they span (hip flexion,
    adduction and rotation, knee, ankle, subtalar) fitted on ``n_samples`` OpenSim poses
    around gait_1, and the calibrated parameters and the ``n_synergies`` (3 or 4) synergy vectors
    of the reference NCP (``reference_results/ncp/NCPResultsV1`` or ``V2``). Returns
    (MuscleActuation, its synergy activations as a DataFrame indexed by time)."""
    if n_synergies not in (3, 4):
        raise SettingsError(f"the sample NCP results have 3 or 4 synergies, not {n_synergies}")
    root = uf_subject_3()
    return cached("sample_muscle_actuation",
                  {"n_synergies": int(n_synergies), "n_samples": int(n_samples),
                   "max_degree": int(max_degree)},
                  lambda: _sample_muscle_actuation(root, n_synergies, n_samples, max_degree,
                                                   show_progress), files=[root])


def _sample_muscle_actuation(root, n_synergies, n_samples, max_degree, show_progress):
    from .reference_files import read_osimx_parameters
    from .surrogate import fit_surrogate

    reference = root / "reference_results" / "ncp" / f"NCPResultsV{n_synergies - 2}"
    data = sample_data("reference_ncp")
    parameters = read_osimx_parameters(
        reference / "UF_Subject_3_reduced_muscles_mtp_ncp.osimx", data.parameters)
    model = root / "models" / "UF_Subject_3_reduced_muscles.osim"
    ik = io.read_storage(root / "preprocessed" / "IKData" / "gait_1.sto", model=str(model),
                         to_radians=True)
    from .opensim_bridge import call

    spanned = call("spanned_coordinates", str(model), list(data.muscles))
    coordinates = [c for c in ik.columns if any(c in v for v in spanned.values())]
    surrogate = fit_surrogate(model, data.muscles, coordinates, ik, n_samples=n_samples,
                              max_degree=max_degree, show_progress=show_progress)
    weights = io.read_storage(reference / "synergyWeights.sto")
    missing = [m for m in data.muscles if m not in weights.columns]
    if missing:
        raise DataError(f"no synergy weights for muscle(s) {missing}",
                        path=reference / "synergyWeights.sto")
    commands = io.read_storage(reference / "gait_1_synergyCommands.sto")
    return (MuscleActuation(list(data.coordinates), surrogate, parameters,
                            weights[data.muscles].to_numpy()), commands)


