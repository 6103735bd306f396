"""The challenge's gait prediction: the synergy-driven design problem with modeled foot
contact (:func:`nmsm.ocp.design`) on the challenge subject, with a submission's
intervention as fixed inputs, and the measures of the predicted cycle.

The impaired subject's synergy-driven tracking (merged synergies, modeled contact) is the
design's reference; the baseline is the design with the weakness and no intervention
(same mean speed, free final time). The intervention's cycle phase 0 is the paretic heel
strike of that reference (fixed, so the profiles do not depend on the solution). Fixed
solver settings and start (the reference): the same submission predicts the same gait.
Units: SI, radians; torques N m, body mass kg.
"""
from __future__ import annotations

import time as _time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import gait
from ..cache import cached
from ..errors import DataError, SolverError
from . import intervention as I
from .measures import gait_measures
from .rules import PARETIC_SIDE
from .subject import ChallengeSubject, load_subject, subject_files

ANKLE = f"ankle_angle_{PARETIC_SIDE}"
#: knots of the exoskeleton torque handed to the design (a multiple of the mesh intervals,
#: so the submission's profile is exact at every node)
EXO_KNOTS = 100
#: vertical-force threshold (N) of the gait events (as the sarcoma study's modeled contact)
EVENT_THRESHOLD = 20.0


@dataclass
class Setup:
    """Everything a prediction needs: the subject, the tracking model, the sample cycle,
    the contact model, the reference (impaired tracking), body mass (kg) and the
    reference's paretic heel-strike phase."""
    subject: ChallengeSubject
    model: object
    data: object
    contact: object
    reference: object
    body_mass: float
    heel_strike_phase: float


def impaired_tracking(subject: ChallengeSubject, model, data, contact, cache_folder=None):
    """The impaired subject's synergy-driven tracking with modeled contact (merged
    synergies tracking their activations, unweakened muscles), cached by subject version
    in ``cache_folder`` (default ``NMSM_CACHE_DIR``; none: computed)."""
    from .. import ocp

    b = subject.settings["baseline"]
    unweakened = subject.muscles.with_strength({m: 1.0 / s for m, s in
                                                subject.weakness.items() if s > 0})

    def compute():
        return ocp.track(model, data, mesh_intervals=int(b["mesh_intervals"]),
                         show_progress=False, muscles=unweakened,
                         synergy_activations=subject.synergy_activations, contact=contact,
                         coordinate_error_deg=1.5)

    return cached("challenge_reference", {"version": subject.version}, compute,
                  files=subject_files(subject.folder), folder=cache_folder)


def heel_strike_phase(result, side=PARETIC_SIDE, threshold=EVENT_THRESHOLD) -> float:
    """Phase in [0, 1) of ``side``'s first heel strike (vertical force rising through
    ``threshold`` N, linearly interpolated) in a result's cycle."""
    k = result.load_bodies.index(f"calcn_{side}")
    fy = result.ground_reactions[:, 6 * k + 1]
    t = (result.time - result.time[0]) / (result.time[-1] - result.time[0])
    up = np.flatnonzero((fy[:-1] < threshold) & (fy[1:] >= threshold))
    if not len(up):
        raise DataError(f"no heel strike of calcn_{side} in the reference cycle")
    i = up[0]
    return float(t[i] + (threshold - fy[i]) / (fy[i + 1] - fy[i]) * (t[i + 1] - t[i]))


def prediction_setup(subject=None, cache_folder=None) -> Setup:
    """The :class:`Setup` of ``subject`` (default the shipped one); the foot contact
    calibration and the reference are computed once per ``cache_folder`` (default
    ``NMSM_CACHE_DIR``; none: every call), under a lock (parallel entries wait)."""
    from .. import ocp
    from ..model import Model

    subject = subject or load_subject()
    model_path, data = ocp.load_sample_gait_data()
    model = ocp.TorqueDrivenModel(model_path, data.load_bodies)
    gcp = cached("challenge_foot_contact", {"version": subject.version, "quick": True},
                 lambda: ocp.sample_foot_contact(quick=True),
                 files=subject_files(subject.folder), folder=cache_folder)
    contact = ocp.ContactModel(model, gcp)
    reference = impaired_tracking(subject, model, data, contact, cache_folder)
    return Setup(subject, model, data, contact, reference, Model.load(model_path).mass,
                 heel_strike_phase(reference))


def design_inputs(setup: Setup, intervention: dict | None) -> dict:
    """The keywords of :func:`nmsm.ocp.design` for a submission's ``intervention`` (parsed
    parts as plain data, None = no intervention), phases shifted so that the submission's
    0 % is the reference's paretic heel strike."""
    iv = intervention or {}
    m, shift = setup.body_mass, setup.heel_strike_phase
    out = {}
    if iv.get("exoskeleton"):
        exo = I.Exoskeleton(tuple(iv["exoskeleton"]["torque_per_kg"]))
        phase = np.arange(EXO_KNOTS) / EXO_KNOTS - shift
        out["exoskeleton_torque"] = {ANKLE: I.exoskeleton_ankle_moment(exo, phase, m)}
    if iv.get("afo"):
        afo = iv["afo"]
        out["orthosis"] = {ANKLE: (afo["stiffness_per_kg"] * m,
                                   float(np.deg2rad(afo["neutral_angle"])))}
    if iv.get("fes"):
        stimulation = {}
        for ch in iv["fes"]:
            windows = []
            for start, end in ch["windows"]:
                a, b = start / 100.0 + shift, end / 100.0 + shift
                windows += [(a - np.floor(a), min(b - np.floor(a), 1.0))]
                if b - np.floor(a) > 1.0:                  # wraps past the cycle's end
                    windows += [(0.0, b - np.floor(a) - 1.0)]
            stimulation[ch["muscle"]] = (float(ch["amplitude"]),
                                         [(s, e) for s, e in windows if e > s])
        out["stimulation"] = stimulation
    training = iv.get("strength_training") or {}
    if training:       # on top of the weakness (the subject's muscles carry it)
        out["strength"] = I.strength_scales(training)
    return out


def predict_gait(setup: Setup, intervention=None, results_dir=None):
    """The design solution for ``intervention`` (SolverError when IPOPT fails)."""
    from .. import ocp

    b = setup.subject.settings["baseline"]
    return ocp.design(setup.model, setup.data, setup.reference, contact=setup.contact,
                      muscles=setup.subject.muscles, show_progress=False,
                      results_dir=results_dir, resume=False,
                      synergy_activation_error=float(b["synergy_activation_error"]),
                      control_error=float(b["control_error"]),
                      coordinate_error_deg=float(b["coordinate_error_deg"]),
                      **design_inputs(setup, intervention))


def result_measures(setup: Setup, result, intervention=None) -> dict:
    """Every challenge measure of a predicted cycle, and the exoskeleton's mean positive
    power (W/kg) when there is one."""
    from ..model import Model
    from ..ocp import TorqueDrivenModel
    from ..sarcoma import BELT_SPEED, result_metabolics

    tm = TorqueDrivenModel(result.model, result.load_bodies)
    q_full, _, _ = tm.full(result.coordinates, result.speeds, result.accelerations)
    frames = Model.load(result.model).body_transforms(q_full, ["calcn_r", "calcn_l", "pelvis"])
    forces = {}
    for side in gait.SIDES:
        k = result.load_bodies.index(f"calcn_{side}")
        forces[side] = result.ground_reactions[:, 6 * k:6 * k + 3]
    muscles = setup.subject.muscles.with_strength(
        design_inputs(setup, intervention).get("strength", {}))
    energy = result_metabolics(result, muscles, setup.body_mass, 1.0)["metabolic_cost"]
    out = gait_measures(result.time, {"r": frames[:, 0, :3, 3], "l": frames[:, 1, :3, 3]},
                        forces, frames[:, 2, :3, 3], BELT_SPEED, threshold=EVENT_THRESHOLD,
                        metabolic_cost=energy, body_mass=setup.body_mass)
    power = None
    if (intervention or {}).get("exoskeleton"):
        exo = I.Exoskeleton(tuple(intervention["exoskeleton"]["torque_per_kg"]))
        start = result.time[0] + setup.heel_strike_phase * (result.time[-1] - result.time[0])
        power = float(I.exoskeleton_positive_power(
            exo, result.time, result.speeds[:, result.coordinate_names.index(ANKLE)], start,
            setup.body_mass))
    return dict(measures=out, exoskeleton_positive_power=power)


def predict(folder, intervention) -> dict:
    """The organizer's predictor (the default of ``nmsm challenge evaluate|score``): the
    gait of the shipped subject with ``intervention``, the result in ``folder``; the subject
    set-up shared by the entries in ``folder``'s parent (``_subject``), or
    ``NMSM_CACHE_DIR`` when set; non-convergence scores nothing and says so."""
    from ..cache import cache_dir

    t0 = _time.perf_counter()
    setup = prediction_setup(cache_folder=cache_dir() or Path(folder).parent / "_subject")
    try:
        result = predict_gait(setup, intervention, results_dir=folder)
    except SolverError as exc:
        return {"converged": False, "message": f"the prediction did not converge: {exc}"}
    out = result_measures(setup, result, intervention)
    return {"converged": True, "measures": out["measures"],
            "exoskeleton_positive_power": out["exoskeleton_positive_power"],
            "message": f"IPOPT {result.solver['status']}, {result.solver['iterations']} "
                       f"iterations, {_time.perf_counter() - t0:.0f} s; subject "
                       f"{setup.subject.version}"}
