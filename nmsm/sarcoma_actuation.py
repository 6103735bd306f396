"""Both legs and the lower back synergy-driven (dissertation section 4.2.4, the pre-surgery
tracking): the muscles of the sample subject's lower-back model
(:mod:`nmsm.trunk_muscles`) on every coordinate they span.

Three muscle groups, each with its own polynomial surrogate of the muscle-tendon geometry
fitted on OpenSim poses of the lower-back model around the gait cycle
(:func:`nmsm.surrogate.fit_surrogate`):

* ``right_leg``: the 43 right-leg muscles on hip flexion / adduction / rotation, knee,
  ankle and subtalar (right);
* ``left_leg``: the 43 left-leg muscles on the same coordinates of the left side;
* ``lower_back``: erector spinae, internal and external oblique of both sides on the
  lumbar joint's three coordinates.

:func:`combine_surrogates` joins them into one :class:`nmsm.surrogate.MuscleSurrogate`
(each muscle keeps its own polynomial in its own spanned coordinates, so the combined
geometry is each group's geometry, unchanged); the actuation's muscle moments on a
coordinate are the sum of the groups' moments on it.

The synergy vectors are those of the lower-back synergy estimate
(:func:`nmsm.trunk_synergies.estimate_trunk_synergies`, six per side): side ``r`` drives the
right leg and the right lower-back muscles, side ``l`` the left ones, so the weight matrix
is block-diagonal by side (:func:`block_synergy_weights` checks it). Parameters: the right
leg's calibrated by the EMG-driven MTP, the left leg's transferred from them
(:func:`nmsm.contralateral.transfer_parameters`), the lower back's from the model
(:func:`full_body_parameters`).

:func:`sample_full_body_control` builds it all for the sample subject (kept in
:mod:`nmsm.cache`); :func:`pre_surgery_tracking` runs the synergy-driven tracking with
modeled contact of both feet and :func:`tracking_report` summarizes it. Units: SI (m, N,
N m, s, rad); RMSE of angles in degrees.
"""
from __future__ import annotations

import time as _time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from .errors import DataError, ModelError
from .muscle import MuscleParameters
from .surrogate import MuscleSurrogate
from .trunk_muscles import LOWER_BACK_MUSCLES, LUMBAR_COORDINATES

#: Right-leg coordinates the leg muscles span (hip, knee, ankle, subtalar).
RIGHT_LEG_COORDINATES = ("hip_flexion_r", "hip_adduction_r", "hip_rotation_r",
                         "knee_angle_r", "ankle_angle_r", "subtalar_angle_r")
#: The same coordinates of the left leg.
LEFT_LEG_COORDINATES = tuple(c[:-2] + "_l" for c in RIGHT_LEG_COORDINATES)
#: The muscle-driven coordinates of the pre-surgery tracking (both legs, lumbar joint).
FULL_BODY_COORDINATES = RIGHT_LEG_COORDINATES + LEFT_LEG_COORDINATES + LUMBAR_COORDINATES
#: Muscle groups (one surrogate each): name -> (model muscle group or muscles, coordinates).
GROUP_COORDINATES = {"right_leg": RIGHT_LEG_COORDINATES, "left_leg": LEFT_LEG_COORDINATES,
                     "lower_back": LUMBAR_COORDINATES}
#: Mesh of the sample's pre-surgery tracking (intervals over the cycle; one solve takes
#: 0.5-1.5 min on 2 cores).
SAMPLE_MESH_INTERVALS = 20
#: Allowable coordinate error (deg) of the sample's pre-surgery tracking and allowable
#: error of its synergy activations (step 3's peak 3-8; their rows of weights sum to 1):
#: with chapter 9's 1.5 deg and 0.2 the fixed synergies hold the motion up to 5.4 deg from
#: the measured one, with these 3.4 deg (see :func:`pre_surgery_tracking`).
SAMPLE_COORDINATE_ERROR_DEG = 0.5
SAMPLE_SYNERGY_ACTIVATION_ERROR = 2.0
#: Acceptance of the pre-surgery tracking (issue 18): residuals (N, N m) and RMSE (deg).
ACCEPTANCE = {"max_residual": 1e-6, "max_coordinate_rmse_deg": 2.0}
#: IPOPT statuses that count as converged.
CONVERGED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


def combine_surrogates(surrogates) -> MuscleSurrogate:
    """One :class:`MuscleSurrogate` of the muscles of ``surrogates`` (a list, or a dict
    group -> surrogate) in order. Each muscle keeps its polynomial and spanned
    coordinates; the coordinates are the union (first appearance order). A coordinate in
    two surrogates must have the same centre and scale there (1e-12), a muscle may appear
    in one only (ModelError naming them). ``fit_info`` keeps every muscle's entry, the
    sampled box per coordinate (``_sampling``: ``low``, ``high``, widened over the
    groups sharing a coordinate) and the groups (``_groups``: group -> muscles)."""
    items = list(surrogates.items()) if isinstance(surrogates, dict) else \
        [(f"group_{k + 1}", s) for k, s in enumerate(surrogates)]
    if not items:
        raise ModelError("combine_surrogates: no surrogate given")
    names, spans, exps, coefs, groups = [], [], [], [], {}
    coords, center, scale, low, high = [], {}, {}, {}, {}
    for group, s in items:
        for i, c in enumerate(s.coordinate_names):
            if c in center:
                if (abs(center[c] - s.center[i]) > 1e-12
                        or abs(scale[c] - s.scale[i]) > 1e-12):
                    raise ModelError(
                        f"combine_surrogates: coordinate '{c}' has centre/scale "
                        f"{center[c]:.6g}/{scale[c]:.6g} in one surrogate and "
                        f"{s.center[i]:.6g}/{s.scale[i]:.6g} in group '{group}'")
            else:
                coords.append(c)
                center[c], scale[c] = float(s.center[i]), float(s.scale[i])
            sampling = s.fit_info.get("_sampling", {})
            if "low" in sampling:
                low[c] = min(low.get(c, np.inf), float(sampling["low"][i]))
                high[c] = max(high.get(c, -np.inf), float(sampling["high"][i]))
        twice = [m for m in s.muscle_names if m in names]
        if twice:
            raise ModelError(f"combine_surrogates: muscle(s) {', '.join(twice)} of group "
                             f"'{group}' are in an earlier group too")
        names += list(s.muscle_names)
        spans += [list(x) for x in s.spanned_coordinates]
        exps += [np.array(e) for e in s.exponents]
        coefs += [np.array(c) for c in s.coefficients]
        groups[group] = list(s.muscle_names)
    info = {m: dict(s.fit_info[m]) for _, s in items for m in s.muscle_names
            if m in s.fit_info}
    if len(low) == len(coords):
        info["_sampling"] = dict(low=[low[c] for c in coords], high=[high[c] for c in coords])
    info["_groups"] = groups
    paths = sorted({s.model_path for _, s in items if s.model_path})
    return MuscleSurrogate(names, coords, spans, exps, coefs,
                           np.array([center[c] for c in coords]),
                           np.array([scale[c] for c in coords]), info,
                           paths[0] if len(paths) == 1 else "; ".join(paths))


def block_synergy_weights(weights: pd.DataFrame, sides: dict, muscle_names) -> np.ndarray:
    """Synergy vectors (n_synergies, n_muscles in ``muscle_names`` order) from a weight
    table (rows = synergies labelled ``<side>_<p>``, columns = muscles; e.g.
    :attr:`nmsm.ncp.NCPResult.synergy_weights`) whose synergies of side ``g`` act only on
    the muscles ``sides[g]``. DataError naming the synergy and the muscle when a weight
    lies outside its side's block, is negative or not finite, when a column is not a
    muscle of the actuation, or when a muscle has no column or no side."""
    names = [str(m) for m in muscle_names]
    unknown = [str(m) for m in weights.columns if str(m) not in names]
    if unknown:
        raise DataError(f"synergy weights for muscle(s) {', '.join(unknown)} not in the "
                        f"actuation ({len(names)} muscles)")
    missing = [m for m in names if m not in [str(c) for c in weights.columns]]
    if missing:
        raise DataError(f"no synergy weights for muscle(s) {', '.join(missing)}")
    side_of = {}
    for side, muscles in sides.items():
        for m in muscles:
            if m in side_of:
                raise DataError(f"muscle '{m}' is on two sides ({side_of[m]}, {side})")
            side_of[str(m)] = str(side)
    without = [m for m in names if m not in side_of]
    if without:
        raise DataError(f"muscle(s) {', '.join(without)} belong to no side "
                        f"({', '.join(sides)})")
    table = weights[names].to_numpy(float)
    if not np.all(np.isfinite(table)) or table.min() < 0:
        r, c = np.argwhere(~(np.isfinite(table) & (table >= 0)))[0]
        raise DataError(f"synergy weight of '{weights.index[r]}' on muscle '{names[c]}' is "
                        f"{table[r, c]} (finite and >= 0 required)")
    for r, label in enumerate(weights.index):
        side = str(label).rsplit("_", 1)[0]
        if side not in sides:
            raise DataError(f"synergy '{label}' is of no side ({', '.join(sides)}): labels "
                            "are <side>_<number>")
        outside = [names[c] for c in np.flatnonzero(table[r]) if side_of[names[c]] != side]
        if outside:
            raise DataError(f"synergy '{label}' of side {side} has weights on muscle(s) "
                            f"{', '.join(outside)} of another side (not block-diagonal)")
    return table


def full_body_parameters(mtp_result, right_parameters: MuscleParameters,
                         model_path) -> MuscleParameters:
    """Hill parameters of the right leg (the MTP result's calibrated values on
    ``right_parameters``), the left leg (transferred from the right) and the lower back
    (the model's, ``model_path``), in that order."""
    from .contralateral import transfer_parameters
    from .trunk_synergies import combine_parameters

    right = mtp_result.muscle_parameters(right_parameters)
    back = MuscleParameters.from_osim(model_path, list(LOWER_BACK_MUSCLES))
    return combine_parameters(right, transfer_parameters(right), back)


def full_body_actuation(surrogates: dict, parameters: MuscleParameters,
                        synergy_weights: pd.DataFrame, sides: dict, coordinates=None,
                        pennation="constant_angle"):
    """The :class:`nmsm.ocp.MuscleActuation` of the groups' ``surrogates`` ({group:
    surrogate}, :func:`combine_surrogates`) on ``coordinates`` (default: every coordinate
    a muscle spans), with ``parameters`` picked for the muscles (DataError for a muscle
    without) and the block-diagonal synergy vectors of ``synergy_weights`` by ``sides``
    (:func:`block_synergy_weights`)."""
    from .ocp import MuscleActuation

    surrogate = combine_surrogates(surrogates)
    names = list(surrogate.muscle_names)
    lacking = [m for m in names if m not in list(parameters.names)]
    if lacking:
        raise DataError(f"no muscle parameters for {', '.join(lacking)}")
    if coordinates is None:
        coordinates = [c for c in surrogate.coordinate_names
                       if any(c in span for span in surrogate.spanned_coordinates)]
    missing = [c for c in coordinates if c not in surrogate.coordinate_names]
    if missing:
        raise ModelError(f"muscle-driven coordinate(s) {', '.join(missing)} are spanned by "
                         f"no muscle of the groups {', '.join(surrogates)}")
    weights = block_synergy_weights(synergy_weights, sides, names)
    return MuscleActuation(list(coordinates), surrogate, parameters.subset(names), weights,
                           pennation)


def tracking_model_moments(model=None, data=None, frames=None) -> pd.DataFrame:
    """Inverse-dynamics moments (N m) of the tracking model on the measured cycle (the
    sample's :func:`nmsm.samples.load_sample_gait_data` by default): the moments the
    synergy-driven tracking's muscles must produce at the measured motion and ground
    reactions, at ``frames`` + 1 equally spaced times over the cycle (default one per
    measured frame); columns ``<coordinate>_moment`` of the actuated coordinates, index
    time (s). (The shipped ``IDData`` moments come from another filtering and model set-up
    and differ from these by up to 7 N m at the subtalar joints of the sample.)"""
    from . import ocp
    from .ocp.data import experimental_targets
    from .ocp.problem import DEFAULTS

    if data is None:
        model_path, data = ocp.load_sample_gait_data()
        model = model if model is not None else model_path
    model = model if isinstance(model, ocp.TorqueDrivenModel) else \
        ocp.TorqueDrivenModel(model, data.load_bodies)
    n = int(frames if frames is not None else len(data.time) - 1)
    exp = experimental_targets(model, data, n, DEFAULTS["contact_threshold"])
    return pd.DataFrame(exp["tau"], columns=[f"{c}_moment" for c in model.actuated],
                        index=pd.Index(data.time[0] + exp["phase"] * data.duration,
                                       name="time"))


@dataclass
class FullBodyControl:
    """The synergy-driven muscles of both legs and the lower back: the actuation, the
    synergy activations of the synergy estimate (DataFrame on its cycle's time) and how
    it was made (``info``: surrogate fit, synergy fit)."""
    muscles: object
    synergy_activations: pd.DataFrame
    info: dict = field(default_factory=dict)

    @property
    def groups(self) -> dict:
        """Surrogate group -> muscles."""
        return dict(self.muscles.surrogate.fit_info["_groups"])


def full_body_control(trunk_result, mtp_result, right_parameters, model_path=None,
                      kinematics=None, n_samples=400, max_degree=4) -> FullBodyControl:
    """:class:`FullBodyControl` from the lower-back synergy estimate ``trunk_result``
    (:class:`nmsm.trunk_synergies.TrunkSynergyResult`) and the right leg's MTP result
    (with the model's ``right_parameters``): one surrogate per group of
    :data:`GROUP_COORDINATES` fitted on ``n_samples`` OpenSim poses (degree <=
    ``max_degree``) of ``model_path`` (default the lower-back model) around
    ``kinematics`` (default the sample's ``IKData/gait_1.sto``, radians)."""
    from . import io, mtp
    from .datasets import uf_subject_3
    from .surrogate import fit_surrogate
    from .trunk_muscles import sample_model

    model_path = str(model_path or sample_model())
    if kinematics is None:
        kinematics = io.read_storage(uf_subject_3() / "preprocessed" / "IKData" / "gait_1.sto",
                                     model=model_path, to_radians=True)
    groups = mtp.read_osim_groups(model_path)
    members = {"right_leg": list(groups["right_leg"]), "left_leg": list(groups["left_leg"]),
               "lower_back": list(LOWER_BACK_MUSCLES)}
    t0 = _time.perf_counter()
    surrogates = {g: fit_surrogate(model_path, members[g], list(GROUP_COORDINATES[g]),
                                   kinematics, n_samples=n_samples, max_degree=max_degree,
                                   show_progress=False)
                  for g in GROUP_COORDINATES}
    t_fit = _time.perf_counter() - t0
    parameters = full_body_parameters(mtp_result, right_parameters, model_path)
    synergies = trunk_result.synergies
    actuation = full_body_actuation(surrogates, parameters, synergies.synergy_weights,
                                    synergies.groups, list(FULL_BODY_COORDINATES))
    commands = synergies.synergy_activations.copy()
    commands.index = pd.Index(commands.index.to_numpy(float), name="time")
    fit = {g: max(max(s.fit_info[m]["validation_length_rms_mm"],
                      s.fit_info[m]["validation_moment_arm_rms_mm"])
                  for m in s.muscle_names) for g, s in surrogates.items()}
    info = dict(model=model_path, n_muscles=len(actuation.muscle_names),
                n_synergies=actuation.n_synergies, sides=dict(synergies.groups),
                surrogate_seconds=t_fit, surrogate_samples=int(n_samples),
                max_degree=int(max_degree), surrogate_worst_validation_rms_mm=fit,
                synergy_rmse=dict(trunk_result.rmse), synergy_vaf=dict(trunk_result.vaf))
    return FullBodyControl(actuation, commands, info)


def sample_full_body_control(n_samples=400, max_degree=4, restarts=3, seed=0,
                             max_activation=1.0, moments="tracking_model",
                             cache_folder=None) -> FullBodyControl:
    """The sample subject's :class:`FullBodyControl`: the chain of
    :func:`nmsm.trunk_synergies.sample_trunk_synergies` (right-leg MTP, left leg, six
    synergies per side; ``restarts``, ``seed``; activations at most ``max_activation``,
    the tracking's bound; the joint moments tracked: ``moments="tracking_model"``, those of
    :func:`tracking_model_moments`, which the tracking's muscles must produce, or
    ``"IDData"``, the shipped files) then :func:`full_body_control`. Kept in
    :mod:`nmsm.cache` (keyed by the arguments, the sample files and nmsm's source), so a
    second call with a cache folder set (``cache_folder``, default ``NMSM_CACHE_DIR``)
    loads it."""
    from .errors import SettingsError

    if moments not in ("tracking_model", "IDData"):
        raise SettingsError(f"moments must be 'tracking_model' or 'IDData', got {moments!r}")
    from .cache import cached
    from .datasets import uf_subject_3
    from .trunk_muscles import sample_model

    def build():
        from . import mtp
        from .trunk_synergies import sample_trunk_synergies

        joint_moments = tracking_model_moments() if moments == "tracking_model" else None
        trunk, _, mtp_result = sample_trunk_synergies(restarts=restarts, seed=seed,
                                                      max_activation=max_activation,
                                                      joint_moments=joint_moments)
        scaled = uf_subject_3() / "models" / "UF_Subject_3_Scaled.osim"
        right = MuscleParameters.from_osim(scaled, list(mtp.read_osim_groups(scaled)
                                                        ["right_leg"]))
        return full_body_control(trunk, mtp_result, right, n_samples=n_samples,
                                 max_degree=max_degree)

    return cached("sample_full_body_control",
                  {"n_samples": int(n_samples), "max_degree": int(max_degree),
                   "restarts": int(restarts), "seed": int(seed),
                   "max_activation": None if max_activation is None else float(max_activation),
                   "moments": str(moments)},
                  build, files=[uf_subject_3(), sample_model()], folder=cache_folder)


def pre_surgery_tracking(control: FullBodyControl, model=None, data=None, contact=None,
                         mesh_intervals=SAMPLE_MESH_INTERVALS,
                         coordinate_error_deg=SAMPLE_COORDINATE_ERROR_DEG,
                         synergy_activation_error=SAMPLE_SYNERGY_ACTIVATION_ERROR,
                         show_progress=False, **options):
    """The synergy-driven tracking of the sample cycle (:func:`nmsm.ocp.track`) with
    ``control``'s muscles on both legs and the lumbar joint, its synergy activations
    tracked and the initial guess, and modeled contact of both feet (``contact``: a
    :class:`nmsm.ocp.ContactModel` or GCP results; default
    :func:`nmsm.samples.sample_foot_contact` with its quick stages). ``model``, ``data``:
    default :func:`nmsm.samples.load_sample_gait_data` (the scaled model, whose skeleton
    is the lower-back model's). Allowable errors ``coordinate_error_deg`` (deg) and
    ``synergy_activation_error``; ``options`` go to :func:`nmsm.ocp.track`. Returns
    ``(SynergyTrackingResult, tracking_report)``; SolverError when IPOPT fails.

    On the sample (mesh 20, :func:`sample_full_body_control`) IPOPT converges with
    residuals below 1e-8, but the coordinates stay 1-3.4 deg RMSE from the measured ones
    (largest at the left knee and hip rotation): twelve fixed synergies span a
    twelve-dimensional set of the fifteen muscle moments at a pose, and the hip flexors
    (iliacus, sartorius) and toe extensors reach activation 1 at some nodes, so the motion
    changes until the muscles can produce its moments. Measured: synergy vectors fitted to
    the shipped ``IDData`` moments without the activation bound, 8.2 deg (5.7 deg with
    these allowable errors); with the bound, 7.8 / 4.5 deg; with the bound and the tracking
    model's moments, 5.4 / 3.4 deg; all muscles twice as strong, 3.9 deg instead of 5.7."""
    from . import ocp

    if data is None:
        model_path, data = ocp.load_sample_gait_data()
        model = model if model is not None else model_path
    model = model if isinstance(model, ocp.TorqueDrivenModel) else \
        ocp.TorqueDrivenModel(model, data.load_bodies)
    if contact is None:
        contact = ocp.sample_foot_contact(quick=True)
    t0 = _time.perf_counter()
    result = ocp.track(model, data, mesh_intervals=mesh_intervals,
                       coordinate_error_deg=coordinate_error_deg, muscles=control.muscles,
                       synergy_activations=control.synergy_activations,
                       synergy_activation_error=synergy_activation_error, contact=contact,
                       show_progress=show_progress, **options)
    seconds = _time.perf_counter() - t0
    return result, tracking_report(result, seconds)


def tracking_report(result, seconds=float("nan")) -> dict:
    """What the pre-surgery tracking must show: IPOPT status and iterations, wall time
    ``seconds``, the largest constraint violation, pelvis residual force (N) and moment
    (N m), the largest muscle-moment error (muscle moment - joint torque, N m), RMSE per
    coordinate (deg) and per translation (m), ground-reaction force RMSE per foot (N, x y
    z) and the largest in % body weight, and whether :data:`ACCEPTANCE` is met."""
    s, m = result.solver, result.metrics
    residual = max(m["max_residual_force"], m["max_residual_moment"],
                   m.get("max_muscle_moment_error", 0.0))
    report = dict(status=s["status"], iterations=int(s["iterations"]),
                  seconds=float(seconds),
                  max_constraint_violation=float(s["max_constraint_violation"]),
                  max_residual_force=float(m["max_residual_force"]),
                  max_residual_moment=float(m["max_residual_moment"]),
                  max_muscle_moment_error=float(m.get("max_muscle_moment_error", np.nan)),
                  coordinate_rmse_deg=dict(m["coordinate_rmse_deg"]),
                  max_coordinate_rmse_deg=float(m["max_coordinate_rmse_deg"]),
                  translation_rmse_m=dict(m["translation_rmse_m"]),
                  ground_reaction_force_rmse=dict(m.get("ground_reaction_force_rmse", {})),
                  ground_reaction_rmse_percent_bw=float(
                      m.get("ground_reaction_rmse_percent_bw", np.nan)))
    report["accepted"] = bool(s["status"] in CONVERGED
                              and residual < ACCEPTANCE["max_residual"]
                              and report["max_constraint_violation"]
                              < ACCEPTANCE["max_residual"]
                              and report["max_coordinate_rmse_deg"]
                              < ACCEPTANCE["max_coordinate_rmse_deg"])
    return report


def _left_outcomes(result, post_surgery_muscles, body_mass, threshold):
    from . import sarcoma

    return sarcoma.outcomes(result, post_surgery_muscles, body_mass, operated_side="l",
                            threshold=threshold)


def full_body_setup(cache_folder=None, mesh_intervals: int = SAMPLE_MESH_INTERVALS):
    """The pelvic sarcoma study on the full-body model, the left side operated (the
    reference's): a :class:`nmsm.sarcoma_sweep.SweepSetup` with the muscles of
    :func:`sample_full_body_control`, modeled contact of both feet (the quick GCP stages,
    the cache entry chapter 9's set-up uses), the reference = :func:`pre_surgery_tracking`
    at ``mesh_intervals``, chapter 9's design options (:data:`nmsm.sarcoma_sweep.
    DESIGN_OPTIONS`) plus the contact, events at :data:`nmsm.sarcoma.CONTACT_EVENT_THRESHOLD`,
    outcomes of the left (operated) side, resected = :func:`nmsm.sarcoma.resected_muscles`
    ``("l")`` and psoas_l scaled. The control, the contact and the tracking are cached in
    ``cache_folder`` (:mod:`nmsm.cache`). Use: ``sarcoma_sweep.run_sweep(folder,
    sarcoma.PSOAS_STRENGTHS, "nmsm.sarcoma_actuation:full_body_setup")``."""
    import functools

    from . import sarcoma
    from .cache import cached
    from .datasets import uf_subject_3
    from .sarcoma_sweep import DESIGN_OPTIONS, SweepSetup, sample_contact_model

    root = uf_subject_3()
    mesh_intervals = int(mesh_intervals)
    control = sample_full_body_control(cache_folder=cache_folder)
    model, data, contact, body_mass = sample_contact_model(cache_folder)
    reference, _ = cached(
        "sarcoma_full_body_pre_surgery",
        {"mesh_intervals": mesh_intervals, "contact": "quick",
         "coordinate_error_deg": SAMPLE_COORDINATE_ERROR_DEG,
         "synergy_activation_error": SAMPLE_SYNERGY_ACTIVATION_ERROR},
        lambda: pre_surgery_tracking(control, model, data, contact=contact,
                                     mesh_intervals=mesh_intervals),
        files=[root], folder=cache_folder)
    threshold = sarcoma.CONTACT_EVENT_THRESHOLD
    return SweepSetup(model, data, reference, control.muscles, body_mass,
                      dict(DESIGN_OPTIONS, contact=contact), threshold,
                      functools.partial(_left_outcomes, threshold=threshold),
                      resected=sarcoma.resected_muscles("l"), psoas=sarcoma.psoas_muscle("l"))
