"""The course's exercises (chapters 1-10) and their reference solutions.

Each reference solution is a function of no arguments that computes the answer with the
library on the sample subject (``nmsm.datasets.uf_subject_3``); it returns the answer, or
a dict with the ``expected`` answer and ``alternatives`` (the same computation with a
typical mistake made, which the check recognises and answers with a hint). A multiple
choice returns the option ``values`` it compared as well. ``nmsm exercises --regenerate``
runs them all and stores the answers with their tolerances (:mod:`nmsm.exercises`).
Units: SI, except where an exercise states its unit (mm, ms, deg, %).
"""
from __future__ import annotations

import functools
import math
import warnings

import numpy as np

from .exercise_checks import (Exercise, Mistake, fraction_for_percent,
                              percent_for_fraction, radians_for_degrees, scaled, sign_flipped)


# ------------------------------------------------------------------ shared sample inputs
@functools.lru_cache(maxsize=None)
def gait_cycle():
    """The sample gait cycle's ground reactions (a table, s, N) and its duration tf (s)."""
    from nmsm import io
    from nmsm.datasets import uf_subject_3

    grf = io.read_storage(uf_subject_3() / "preprocessed" / "GRFData" / "gait_1.sto")
    return grf, float(grf.index[-1] - grf.index[0])


@functools.lru_cache(maxsize=None)
def raw_emg():
    """The raw EMG of the gait trial (V, 1000 Hz)."""
    from nmsm import io
    from nmsm.datasets import uf_subject_3

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return io.read_storage(uf_subject_3() / "emg" / "GaitTrial48_EMG.mot")


@functools.lru_cache(maxsize=None)
def right_leg(source="reference_ncp"):
    """Chapter 5's 9-muscle right-leg data (:func:`nmsm.samples.sample_data`)."""
    from nmsm import samples

    return samples.sample_data(source)


# ------------------------------------------------------------------ chapter 1
def ch1_lowpass_cutoff():
    """EMG envelope low-pass cutoff (Hz) with the factor 6 / tf instead of 3.5 / tf."""
    from nmsm import preprocessing as pp

    grf, tf = gait_cycle()
    steps = pp.emg_steps(raw_emg()[["TibAnt"]], cycle_period=tf, lowpass_factor=6.0)
    default = pp.emg_steps(raw_emg()[["TibAnt"]], cycle_period=tf)
    return {"expected": steps.lowpass_cutoff,
            "alternatives": {"default factor": default.lowpass_cutoff,
                             "period": 1.0 / steps.lowpass_cutoff}}


def ch1_filtfilt_gain():
    """Gain of the forward-backward envelope low-pass (3.5 / tf, 1000 Hz) at twice its
    cutoff frequency (a number between 0 and 1)."""
    from nmsm import preprocessing as pp

    grf, tf = gait_cycle()
    cutoff = 3.5 / tf
    gain = pp.filtfilt_gain(np.array([2 * cutoff]), 1000.0, cutoff, "low")
    return float(gain[0])


def ch1_stance_percent():
    """Right-foot stance (%) of the cycle: the share of frames in which the right vertical
    ground reaction force exceeds 50 N."""
    grf, tf = gait_cycle()
    right = 100.0 * np.mean(grf["ground_force_2_vy"] > 50.0)
    return {"expected": float(right),
            "alternatives": {"left": float(100.0 * np.mean(grf["ground_force_1_vy"] > 50.0)),
                             "20 N": float(100.0 * np.mean(grf["ground_force_2_vy"] > 20.0))}}


def ch1_envelope_plot():
    """The TibAnt envelope with the low-pass factor 7 over the cycle (101 frames),
    divided by its largest value."""
    from nmsm import preprocessing as pp

    grf, tf = gait_cycle()
    start, end = grf.index[0], grf.index[-1]

    def curve(factor, normalize=True):
        env = pp.emg_envelope(raw_emg()[["TibAnt"]], tf, lowpass_factor=factor)
        cycle = pp.resample_cycle(env, n_frames=101, start=start, end=end)["TibAnt"].to_numpy()
        return cycle / cycle.max() if normalize else cycle

    return {"expected": curve(7.0).tolist(),
            "alternatives": {"default factor": curve(3.5).tolist(),
                             "not normalized": curve(7.0, normalize=False).tolist()}}


# ------------------------------------------------------------------ chapter 2
def _jmp_models():
    from nmsm.dynamics import Skeleton
    from nmsm.datasets import uf_subject_3

    root = uf_subject_3()
    return (Skeleton.from_osim(root / "models" / "UF_Subject_3_Scaled.osim"),
            Skeleton.from_osim(root / "reference_results" / "jmp"
                               / "UF_Subject_3_Scaled_Simultaneous.osim"))


def _axis_angle_deg(joint):
    from nmsm import jmp

    scaled_model, personalized = _jmp_models()
    a = jmp.joint_axis(scaled_model, joint)[1]
    b = jmp.joint_axis(personalized, joint)[1]
    return math.degrees(math.acos(min(1.0, abs(float(np.dot(a, b))))))


def ch2_free_ankle():
    """Angle (deg) between the ankle flexion axis of the scaled model and of the
    reference's simultaneous JMP model (the ankle axis is one of the freed parameters)."""
    return _axis_angle_deg("ankle_r")


def ch2_knee_axis():
    """The same for the knee flexion axis (deg)."""
    return _axis_angle_deg("knee_r")


def ch2_hip_shift():
    """Distance (mm) the JMP moved the right hip joint centre in the pelvis frame."""
    from nmsm import jmp

    scaled_model, personalized = _jmp_models()
    a = jmp.joint_axis(scaled_model, "hip_r")[0]
    b = jmp.joint_axis(personalized, "hip_r")[0]
    return 1000.0 * float(np.linalg.norm(b - a))


# ------------------------------------------------------------------ chapter 3
def ch3_slack_passive():
    """Largest passive force (N) of soleus_r over the gait cycle when every tendon slack
    length is 5 % shorter (calibrated parameters of chapter 5's right leg)."""
    from nmsm import muscle

    d = right_leg()
    p, k = d.parameters, d.muscles.index("soleus_r")
    shorter = muscle.passive_muscle_force(d.muscle_tendon_lengths, p,
                                          tendon_slack_length=0.95 * p.tendon_slack_length)
    same = muscle.passive_muscle_force(d.muscle_tendon_lengths, p)
    return {"expected": float(shorter[:, k].max()),
            "alternatives": {"unchanged": float(same[:, k].max())}}


def ch3_activation_time():
    """Time (ms) for the activation to pass 0.5 after a step of the excitation from 0 to 1,
    with an activation time constant of 30 ms instead of 15 ms (1 ms steps)."""
    from nmsm import muscle

    def half_time(tau):
        excitation = np.r_[np.zeros(5), np.ones(400)]
        a = muscle.activation_dynamics(excitation, 0.001, tau, initial_activation=0.0)[:, 0]
        return float(np.argmax(a > 0.5) - 5)      # frames after the step = ms

    return {"expected": half_time(0.030), "alternatives": {"15 ms": half_time(0.015)}}


def ch3_which_parameter():
    """Which +10 % change of soleus_r changes its peak tendon force over the cycle the
    most (with the measured activations)? Values: the change of the peak in %."""
    from nmsm import muscle

    d = right_leg()
    p, k = d.parameters, d.muscles.index("soleus_r")
    act = d.activations[d.muscles].to_numpy()

    def peak(**changed):
        f = muscle.muscle_tendon_force(act, d.muscle_tendon_lengths,
                                       d.muscle_tendon_velocities, p, **changed)
        return float(f[:, k].max())

    base = peak()
    values = {"a": peak(max_isometric_force=1.1 * p.max_isometric_force),
              "b": peak(optimal_fiber_length=1.1 * p.optimal_fiber_length),
              "c": peak(tendon_slack_length=1.1 * p.tendon_slack_length)}
    values = {k_: 100.0 * (v / base - 1.0) for k_, v in values.items()}
    best = max(values, key=lambda x: abs(values[x]))
    return {"expected": best, "values": values, "alternatives": {}}


# ------------------------------------------------------------------ chapter 4
def ch4_spring_force():
    """Vertical spring force (N) of one contact element 5 mm below its resting length with
    twice the chapter's stiffness (5000 N/m instead of 2500 N/m)."""
    from nmsm import contact

    return {"expected": float(contact.spring_force(-0.005, 5000.0, 0.0)),
            "alternatives": {"2500 N/m": float(contact.spring_force(-0.005, 2500.0, 0.0)),
                             "mm": float(contact.spring_force(-5.0, 5000.0, 0.0))}}


def ch4_coarser_grid():
    """Number of contact elements under the right foot with a coarser grid: 4 across and
    8 along the foot instead of 5 x 11."""
    from nmsm import gcp, io
    from nmsm.dynamics import Skeleton

    from nmsm.settings import parse_template

    defaults = {**parse_template(gcp.SETTINGS_TEMPLATE), **gcp.sample_settings()}
    settings = {**defaults, "grid_width": 4, "grid_height": 8}
    foot = gcp.foot_model(Skeleton.from_osim(settings["model"]), settings["hindfoot_body"],
                          settings["toes_body"])
    static = io.read_trc(settings["static_markers"])
    return {"expected": float(len(gcp.build_grid(foot, static, settings))),
            "alternatives": {"default grid": float(len(gcp.build_grid(foot, static, defaults))),
                             "rectangle": 32.0}}


def ch4_doubling():
    """Doubling the stiffness: how does the spring force 5 mm below the resting length
    change? Values: the force ratio (5000 N/m over 2500 N/m)."""
    from nmsm import contact

    ratio = float(contact.spring_force(-0.005, 5000.0, 0.0) / contact.spring_force(-0.005, 2500.0, 0.0))
    answer = "b" if abs(ratio - 2.0) <= 0.02 else ("a" if ratio < 2.0 else "c")
    return {"expected": answer, "values": {"a": ratio, "b": ratio, "c": ratio}, "alternatives": {}}


# ------------------------------------------------------------------ chapter 5
@functools.lru_cache(maxsize=None)
def _vaf_curve(counts):
    from nmsm import synergies

    return synergies.vaf_curve(right_leg().activations, counts, restarts=5)


def ch5_two_vs_four():
    """Gain in VAF (percentage points) from 2 to 4 synergies on the reference's activations."""
    curve = _vaf_curve(tuple(range(1, 7)))
    return 100.0 * (curve[4].vaf - curve[2].vaf)


def ch5_count_99():
    """Synergy count chosen with the threshold VAF >= 99 % instead of 95 %."""
    from nmsm import synergies

    curve = _vaf_curve(tuple(range(1, 7)))
    return {"expected": float(synergies.choose_synergy_count(curve, 0.99)),
            "alternatives": {"95 %": float(synergies.choose_synergy_count(curve, 0.95))}}


def ch5_vaf_plot():
    """VAF (%) of 1, 2, ... 6 synergies (the curve to plot)."""
    curve = _vaf_curve(tuple(range(1, 7)))
    return [100.0 * curve[n].vaf for n in range(1, 7)]


# ------------------------------------------------------------------ chapter 6
@functools.lru_cache(maxsize=None)
def _tracking_inputs():
    from nmsm import ocp
    from nmsm.model import Model
    from nmsm.datasets import uf_subject_3

    root = uf_subject_3()
    model_path = root / "models" / "UF_Subject_3_Scaled.osim"
    data = ocp.load_gait_data(model_path, root / "preprocessed" / "IKData" / "gait_1.sto",
                              root / "preprocessed" / "GRFData" / "gait_1.sto",
                              root / "settings" / "ExternalForces.xml")
    model = ocp.TorqueDrivenModel(model_path, data.load_bodies)
    return model, data, Model.load(model_path).mass


def ch6_mesh_interval():
    """Duration (ms) of one mesh interval with 60 intervals instead of 40."""
    model, data, mass = _tracking_inputs()
    return {"expected": 1000.0 * data.duration / 60,
            "alternatives": {"nodes": 1000.0 * data.duration / 61,
                             "40 intervals": 1000.0 * data.duration / 40}}


def _measured_residual_forces():
    from nmsm import ocp

    model, data, mass = _tracking_inputs()
    tau = ocp.experimental_targets(model, data, 60, 10.0)["tau_all"][:, model.residual_index]
    names = list(model.residual)
    return {n: float(np.abs(tau[:, names.index(n)]).max()) for n in ("pelvis_tx", "pelvis_ty", "pelvis_tz")}, mass


def ch6_residual_bw():
    """Peak vertical pelvis residual force of the measured data (60 intervals) in % of
    body weight (the force tracking must remove)."""
    peaks, mass = _measured_residual_forces()
    return {"expected": 100.0 * peaks["pelvis_ty"] / (9.81 * mass),
            "alternatives": {"newtons": peaks["pelvis_ty"],
                             "per kg": 100.0 * peaks["pelvis_ty"] / mass}}


def ch6_largest_residual():
    """Which pelvis residual force has the largest peak in the measured data? Values: N."""
    peaks, mass = _measured_residual_forces()
    values = dict(zip("abc", (peaks["pelvis_tx"], peaks["pelvis_ty"], peaks["pelvis_tz"])))
    return {"expected": max(values, key=values.get), "values": values, "alternatives": {}}


# ------------------------------------------------------------------ chapter 7
PLANTARFLEXORS = ("soleus_r", "gasmed_r")


def _ankle_capacity(strength):
    """Largest ankle plantarflexion moment (N m, positive) the right leg's muscles can
    give at full activation, per frame, with the plantarflexors' strength scaled."""
    from nmsm import muscle

    d = right_leg()
    p = d.parameters
    fmax = np.array([f * (strength if m in PLANTARFLEXORS else 1.0)
                     for m, f in zip(d.muscles, p.max_isometric_force)])
    forces = muscle.muscle_tendon_force(np.ones_like(d.muscle_tendon_lengths),
                                        d.muscle_tendon_lengths, d.muscle_tendon_velocities,
                                        p, max_isometric_force=fmax)
    ankle = d.coordinates.index("ankle_angle_r")
    arms = d.moment_arms[:, :, ankle]
    plantar = np.where(arms < 0, forces * arms, 0.0).sum(axis=1)   # plantarflexing muscles
    return -plantar, -d.inverse_dynamics_moments[:, ankle]


def ch7_weak_plantarflexors():
    """Peak plantarflexion capacity (N m) over the cycle with soleus_r and gasmed_r at 50 %."""
    weak, required = _ankle_capacity(0.5)
    full, required = _ankle_capacity(1.0)
    return {"expected": float(weak.max()), "alternatives": {"full strength": float(full.max())}}


def ch7_capacity_margin():
    """At 60 % plantarflexor strength, does the capacity still exceed the measured ankle
    plantarflexion moment at every frame? Values: the smallest margin (N m)."""
    weak, required = _ankle_capacity(0.6)
    margin = float(np.min(weak - required))
    return {"expected": "a" if margin > 0 else "b", "values": {"a": margin, "b": margin},
            "alternatives": {}}


def ch7_threshold_strength():
    """The lowest plantarflexor strength (% of the calibrated) at which the capacity still
    covers the measured ankle moment at every frame (bisection to 0.01 %)."""
    def margin(strength):
        weak, required = _ankle_capacity(strength)
        return float(np.min(weak - required))

    low, high = 0.0, 1.0                      # margin(low) < 0 < margin(high)
    while high - low > 1e-4:
        middle = 0.5 * (low + high)
        low, high = (middle, high) if margin(middle) < 0 else (low, middle)
    full, required = _ankle_capacity(1.0)
    peak_only = required.max() / full.max()     # the (wrong) comparison of the peaks alone
    return {"expected": 100.0 * high, "alternatives": {"peak only": 100.0 * float(peak_only)}}


# ------------------------------------------------------------------ chapter 8
def ch8_muscle_mass():
    """Mass (kg) of soleus_r with the specific tension 0.25 MPa (OpenSim's default)
    instead of 0.6 MPa."""
    from nmsm import metabolics

    d = right_leg()
    k = d.muscles.index("soleus_r")
    fmax, lopt = d.parameters.max_isometric_force[k], d.parameters.optimal_fiber_length[k]
    return {"expected": float(metabolics.muscle_mass(fmax, lopt, specific_tension=0.25e6)),
            "alternatives": {"0.6 MPa": float(metabolics.muscle_mass(fmax, lopt))}}


def ch8_model_ratio():
    """Ratio of the Umberger (U10) to the Bhargava (B04) isometric heat rate at the
    activation 0.05 (walking) instead of 0.5."""
    from nmsm import metabolics

    def ratio(a):
        return float(metabolics.heat_rate_at_constant_activation("U10", [a])[0]
                     / metabolics.heat_rate_at_constant_activation("B04", [a])[0])

    return {"expected": ratio(0.05), "alternatives": {"a = 0.5": ratio(0.5)}}


def _b04_energy(source):
    from nmsm import metabolics

    d = right_leg(source)
    p = d.parameters
    act = d.activations[d.muscles].to_numpy()
    state = metabolics.rigid_tendon_state(act, act, d.muscle_tendon_lengths,
                                          d.muscle_tendon_velocities, p)
    mp = metabolics.MetabolicParameters.from_muscles(d.muscles, p.max_isometric_force,
                                                     p.optimal_fiber_length)
    rates = metabolics.bhargava2004(state, mp)
    return metabolics.metabolic_cost(d.time, rates.per_muscle.sum(axis=1))


def ch8_activation_source():
    """Which activation source gives the 9 muscles the higher B04 energy over the cycle:
    (a) the reference's NCP activations or (b) its MTP activations? Values: J."""
    values = {"a": _b04_energy("reference_ncp"), "b": _b04_energy("reference_mtp")}
    return {"expected": max(values, key=values.get), "values": values, "alternatives": {}}


def ch8_cost_of_transport():
    """Cost of transport (J/kg/m) of the 9 muscles' B04 energy (NCP activations): body
    mass of the scaled model, distance = belt speed 1.4 m/s x cycle duration."""
    from nmsm import metabolics
    from nmsm.model import Model
    from nmsm.datasets import uf_subject_3

    d = right_leg()
    mass = Model.load(uf_subject_3() / "models" / "UF_Subject_3_Scaled.osim").mass
    distance = 1.4 * float(d.time[-1] - d.time[0])
    energy = _b04_energy("reference_ncp")
    return {"expected": metabolics.cost_of_transport(energy, mass, distance),
            "alternatives": {"weight": metabolics.cost_of_transport(energy, 9.81 * mass, distance),
                             "no distance": energy / mass}}


# ------------------------------------------------------------------ chapter 9
HIP_FLEXORS = ("iliacus_r", "psoas_r", "recfem_r", "sart_r", "tfl_r", "addlong_r")


@functools.lru_cache(maxsize=None)
def _hip_flexor_forces():
    from nmsm import muscle
    from nmsm.datasets import uf_subject_3

    path = uf_subject_3() / "models" / "UF_Subject_3_Scaled.osim"
    p = muscle.MuscleParameters.from_osim(path, list(HIP_FLEXORS))
    return dict(zip(p.names, (float(f) for f in p.max_isometric_force)))


def _remaining_percent(scales):
    fmax = _hip_flexor_forces()
    return 100.0 * sum(f * scales.get(m, 1.0) for m, f in fmax.items()) / sum(fmax.values())


def ch9_one_more_muscle():
    """Hip-flexor strength left (% of the summed max isometric force of HIP_FLEXORS)
    after the surgery with the psoas at 50 % and addlong_r removed as well."""
    from nmsm import sarcoma

    more = sarcoma.surgery_scales(0.5, resected=list(sarcoma.RESECTED_MUSCLES) + ["addlong_r"])
    usual = sarcoma.surgery_scales(0.5)
    return {"expected": _remaining_percent(more),
            "alternatives": {"usual resection": _remaining_percent(usual)}}


def ch9_temporal_symmetry():
    """Temporal symmetry of the measured cycle: left step time / stride time, the
    events from the vertical ground reactions (20 N)."""
    from nmsm import gait

    grf, tf = gait_cycle()
    t = grf.index.to_numpy()
    strikes, offs = {}, {}
    for side, column in (("r", "ground_force_2_vy"), ("l", "ground_force_1_vy")):
        strikes[side], offs[side] = gait.contact_events(t, grf[column].to_numpy(), 20.0)
    right = [s for s in strikes["r"]]
    start = right[0] if right and right[0] - t[0] < 0.05 else t[0]
    end = right[-1] if len(right) > 1 else t[-1]
    ev = gait.CycleEvents.from_contacts("r", start, end, strikes, offs)
    left_step = ev.next_heel_strike - ev.opposite_heel_strike   # left strike -> right strike
    return gait.temporal_symmetry(left_step, ev.stride_time)


def ch9_largest_flexor():
    """After the surgery with the psoas at 150 %, which of these hip flexors is the
    strongest (largest max isometric force after the surgery)? Values: N."""
    from nmsm import sarcoma

    scales = sarcoma.surgery_scales(1.5)
    fmax = _hip_flexor_forces()
    options = dict(zip("abc", ("recfem_r", "addlong_r", "psoas_r")))
    values = {k: fmax[m] * scales.get(m, 1.0) for k, m in options.items()}
    return {"expected": max(values, key=values.get), "values": values, "alternatives": {}}


# ------------------------------------------------------------------ chapter 10
@functools.lru_cache(maxsize=None)
def _challenge_body_mass():
    """Body mass (kg) of the challenge subject's model (the sample gait's)."""
    from nmsm import ocp
    from nmsm.model import Model

    return float(Model.load(ocp.load_sample_gait_data()[0]).mass)


def _shipped_entry(name):
    from nmsm.challenge import read_submission
    from nmsm.challenge.subject import subject_folder

    return read_submission(subject_folder() / "entries" / f"{name}.toml")


def ch10_torque_between_nodes():
    """The shipped exoskeleton entry's plantarflexion torque (N m) at 45 % of the cycle
    for the challenge subject (nodes in N m/kg at phases k / n, linear in between)."""
    from nmsm.challenge import intervention

    exo = _shipped_entry("exoskeleton").exoskeleton
    mass = _challenge_body_mass()
    torque = float(intervention.exoskeleton_torque(exo, np.array([0.45]), mass)[0])
    nodes = np.asarray(exo.torque_per_kg, float)
    before = int(0.45 * len(nodes))           # the nodes at phases k / n around 45 %
    return {"expected": torque,
            "alternatives": {"per kg": torque / mass,
                             "node before": float(nodes[before] * mass),
                             "node after": float(nodes[(before + 1) % len(nodes)] * mass)}}


def ch10_cost_penalty():
    """The points the shipped exoskeleton entry loses for its higher cost of transport
    (the leaderboard of the shipped entries)."""
    import pandas as pd

    from nmsm.challenge import score as scoring
    from nmsm.challenge.subject import subject_folder

    board = pd.read_csv(subject_folder() / "leaderboard_v1.csv", index_col="file")
    change = board.at["exoskeleton.toml", "cost_of_transport"] / \
        board.at["none.toml", "cost_of_transport"] - 1.0
    penalty = 100.0 * scoring.COT_WEIGHT * max(0.0, change)
    return {"expected": penalty,
            "alternatives": {"no weight": 100.0 * max(0.0, change),
                             "fraction": scoring.COT_WEIGHT * max(0.0, change)}}


REJECTION_CANDIDATES = {
    "a": "[exoskeleton]\ntorque_per_kg = [0.0, 0.05, 0.25, 0.05]\n",
    "b": "[[fes]]\nmuscle = \"soleus_r\"\namplitude = 0.35\nwindows = [[30.0, 55.0]]\n",
    "c": "[[strength_training]]\nmuscle = \"gasmed_r\"\nincrease = 0.2\n",
}


def ch10_rejected_submission():
    """Which of the three interventions (:data:`REJECTION_CANDIDATES`, each under the
    same header) does the scorer reject? Values: the number of problems it lists."""
    from nmsm.challenge import SubmissionError, parse_submission

    header = 'challenge_version = 1\nteam = "t"\ncontact = "t@example.org"\n\n'
    values = {}
    for key, body in REJECTION_CANDIDATES.items():
        try:
            parse_submission(header + body)
            values[key] = 0
        except SubmissionError as exc:
            values[key] = len(exc.problems)
    rejected = [k for k, v in values.items() if v]
    if len(rejected) != 1:
        raise AssertionError(f"exactly one candidate must be rejected: {values}")
    return {"expected": rejected[0], "values": values, "alternatives": {}}


# ------------------------------------------------------------------ the catalog
_MM = scaled("metres", 0.001, "this looks like metres: the answer is asked in millimetres")
_MS = scaled("seconds", 0.001, "this looks like seconds: the answer is asked in milliseconds")

EXERCISES = (
    Exercise("ch1.lowpass-cutoff", 1, "A faster EMG envelope", "number", ch1_lowpass_cutoff,
             unit="Hz", rtol=0.005, mistakes=(
                 Mistake("default factor", "that is the default 3.5 / tf: set lowpass_factor=6.0",
                         alternative="default factor"),
                 Mistake("period", "that is a period in seconds: the cutoff is a frequency (1 / s)",
                         alternative="period"),
                 scaled("rad/s", 2 * math.pi, "that is an angular frequency (rad/s): give hertz"))),
    Exercise("ch1.filtfilt-gain", 1, "What survives the envelope filter", "number",
             ch1_filtfilt_gain, unit="", rtol=0.01, mistakes=(
                 Mistake("one pass", "that is one pass |H|: the forward-backward gain is |H|^2",
                         transform=lambda v: v ** 0.5),
                 percent_for_fraction())),
    Exercise("ch1.stance-percent", 1, "Stance with a 50 N threshold", "number",
             ch1_stance_percent, unit="%", atol=0.6, rtol=0.0, mistakes=(
                 Mistake("left column", "that is the left foot (ground_force_1_vy): the right "
                         "foot is on force plate 2", alternative="left"),
                 Mistake("20 N", "that is the 20 N threshold: use 50 N", alternative="20 N"),
                 fraction_for_percent())),
    Exercise("ch1.envelope-plot", 1, "Plot a smoother or rougher envelope", "series",
             ch1_envelope_plot, rtol=0.02, mistakes=(
                 Mistake("default factor", "that is the default envelope: use lowpass_factor=7.0",
                         alternative="default factor"),
                 Mistake("not normalized", "divide the curve by its largest value",
                         alternative="not normalized"))),
    Exercise("ch2.free-ankle", 2, "How far did the ankle axis turn?", "number", ch2_free_ankle,
             unit="deg", rtol=0.01, mistakes=(radians_for_degrees(),
                                              Mistake("supplement", "one axis points the other way: "
                                                      "the angle between two lines is at most 90 deg "
                                                      "(use abs of the dot product)",
                                                      transform=lambda v: 180.0 - v))),
    Exercise("ch2.knee-axis", 2, "And the knee axis?", "number", ch2_knee_axis, unit="deg",
             rtol=0.01, mistakes=(radians_for_degrees(),
                                  Mistake("supplement", "one axis points the other way: use "
                                          "abs of the dot product", transform=lambda v: 180.0 - v))),
    Exercise("ch2.hip-shift", 2, "How far did the hip centre move?", "number",
             ch2_hip_shift, unit="mm", rtol=0.01, mistakes=(_MM,)),
    Exercise("ch3.slack-passive", 3, "Shorter tendons, more passive force", "number",
             ch3_slack_passive, unit="N", rtol=0.01, mistakes=(
                 Mistake("unchanged", "that is the passive force with the calibrated slack "
                         "lengths: pass tendon_slack_length=0.95 * ...", alternative="unchanged"),
                 scaled("kN", 0.001, "this looks like kilonewtons: give newtons")),
             close_hint="scale every slack length by 0.95 and take soleus_r's column"),
    Exercise("ch3.activation-time", 3, "A slower activation", "number", ch3_activation_time,
             unit="ms", atol=1.0, rtol=0.0, mistakes=(
                 Mistake("15 ms", "that is the 15 ms time constant: use 0.030 s",
                         alternative="15 ms"), _MS)),
    Exercise("ch3.which-parameter", 3, "Which parameter moves the force most?", "choice",
             ch3_which_parameter, unit="%", options={
                 "a": "max isometric force +10 %", "b": "optimal fibre length +10 %",
                 "c": "tendon slack length +10 %"}),
    Exercise("ch4.spring-force", 4, "A stiffer spring", "number", ch4_spring_force, unit="N",
             rtol=0.01, mistakes=(
                 Mistake("2500 N/m", "that is the chapter's 2500 N/m: double the stiffness",
                         alternative="2500 N/m"),
                 Mistake("mm", "the height went in as millimetres: the function takes metres "
                         "(-0.005)", alternative="mm"),
                 sign_flipped("the sign is wrong: compress the spring (a height below the "
                              "resting length, negative)"))),
    Exercise("ch4.coarser-grid", 4, "A coarser spring grid", "number", ch4_coarser_grid,
             unit="elements", atol=0.1, rtol=0.0, mistakes=(
                 Mistake("default grid", "that is the default 5 x 11 grid: set grid_width=4, "
                         "grid_height=8", alternative="default grid"),
                 Mistake("rectangle", "4 x 8 is the rectangle: only the nodes inside the shoe "
                         "outline become elements - build the grid", alternative="rectangle"))),
    Exercise("ch4.doubling", 4, "Twice the stiffness, twice the force?", "choice",
             ch4_doubling, options={"a": "less than doubles", "b": "doubles (within 1 %)",
                                    "c": "more than doubles"}),
    Exercise("ch5.two-vs-four", 5, "Two or four synergies", "number", ch5_two_vs_four,
             unit="percentage points", atol=0.05, rtol=0.02, mistakes=(
                 fraction_for_percent(),
                 sign_flipped("the sign is wrong: VAF(4) - VAF(2) (more synergies explain more)"))),
    Exercise("ch5.count-99", 5, "A stricter VAF threshold", "number", ch5_count_99,
             unit="synergies", atol=0.1, rtol=0.0, mistakes=(
                 Mistake("95 %", "that is the count at 95 %: use threshold=0.99",
                         alternative="95 %"),)),
    Exercise("ch5.vaf-plot", 5, "Plot the VAF curve from one synergy", "series", ch5_vaf_plot,
             unit="%", rtol=0.005, mistakes=(fraction_for_percent(),)),
    Exercise("ch6.mesh-interval", 6, "A finer collocation mesh", "number", ch6_mesh_interval,
             unit="ms", rtol=0.002, mistakes=(
                 Mistake("nodes", "that divides by the 61 nodes: a mesh of N intervals has N + 1 "
                         "nodes", alternative="nodes"),
                 Mistake("40 intervals", "that is the chapter's 40 intervals: use 60",
                         alternative="40 intervals"), _MS)),
    Exercise("ch6.residual-bw", 6, "How large is the residual?", "number", ch6_residual_bw,
             unit="% body weight", rtol=0.01, mistakes=(
                 Mistake("newtons", "that is newtons: divide by the body weight m g and give %",
                         alternative="newtons"),
                 Mistake("per kg", "that is per kg of body mass: divide by the weight m g "
                         "(N), not the mass", alternative="per kg"),
                 fraction_for_percent())),
    Exercise("ch6.largest-residual", 6, "Which residual force is largest?", "choice",
             ch6_largest_residual, unit="N", options={
                 "a": "fore-aft (pelvis_tx)", "b": "vertical (pelvis_ty)",
                 "c": "medio-lateral (pelvis_tz)"}),
    Exercise("ch7.weak-plantarflexors", 7, "Another weakened muscle group", "number",
             ch7_weak_plantarflexors, unit="N m", rtol=0.01, mistakes=(
                 Mistake("full strength", "that is the full-strength capacity: scale soleus_r and "
                         "gasmed_r to 50 %", alternative="full strength"),
                 sign_flipped("give the plantarflexion moment as a positive number"))),
    Exercise("ch7.capacity-margin", 7, "Is the weakened ankle strong enough?", "choice",
             ch7_capacity_margin, unit="N m", options={
                 "a": "yes, at every frame", "b": "no, at some frames"}),
    Exercise("ch7.threshold-strength", 7, "How weak may the plantarflexors get?", "number",
             ch7_threshold_strength, unit="%", atol=0.3, rtol=0.0, mistakes=(
                 percent_for_fraction(),
                 Mistake("peak only", "that compares only the peaks: the capacity must cover "
                         "the moment at every frame (the margin's minimum)",
                         alternative="peak only"))),
    Exercise("ch8.muscle-mass", 8, "Muscle mass and specific tension", "number",
             ch8_muscle_mass, unit="kg", rtol=0.01, mistakes=(
                 Mistake("0.6 MPa", "that is the default 0.6 MPa: pass specific_tension=0.25e6",
                         alternative="0.6 MPa"),
                 scaled("grams", 1000.0, "this looks like grams: give kilograms"),
                 scaled("MPa", 1e6, "the specific tension went in as 0.25: it is in Pa (0.25e6)"))),
    Exercise("ch8.model-ratio", 8, "Umberger vs Bhargava at walking activations", "number",
             ch8_model_ratio, rtol=0.01, mistakes=(
                 Mistake("a = 0.5", "that is the ratio at a = 0.5: walking activations are near 0.05",
                         alternative="a = 0.5"),
                 Mistake("inverted", "that is B04 / U10: divide the U10 rate by the B04 rate",
                         transform=lambda v: 1.0 / v))),
    Exercise("ch8.activation-source", 8, "A different activation source", "choice",
             ch8_activation_source, unit="J", options={
                 "a": "the NCP activations", "b": "the MTP activations"}),
    Exercise("ch8.cost-of-transport", 8, "Cost of transport of nine muscles", "number",
             ch8_cost_of_transport, unit="J/kg/m", rtol=0.01, mistakes=(
                 Mistake("weight", "that divides by the weight (N): the cost of transport is per "
                         "kg of body mass", alternative="weight"),
                 Mistake("no distance", "that is J/kg: divide by the distance walked in the cycle",
                         alternative="no distance"))),
    Exercise("ch9.one-more-muscle", 9, "One more muscle removed", "number",
             ch9_one_more_muscle, unit="%", rtol=0.005, mistakes=(
                 Mistake("usual resection", "that is the usual resection: add addlong_r to the "
                         "resected muscles", alternative="usual resection"),
                 fraction_for_percent())),
    Exercise("ch9.temporal-symmetry", 9, "Temporal symmetry before surgery", "number",
             ch9_temporal_symmetry, rtol=0.01, mistakes=(
                 Mistake("right step", "that is the right step time: the non-operated side is the "
                         "left", transform=lambda v: 1.0 - v),
                 percent_for_fraction())),
    Exercise("ch9.largest-flexor", 9, "Who flexes the hip without the psoas?", "choice",
             ch9_largest_flexor, unit="N", options={
                 "a": "rectus femoris (recfem_r)", "b": "adductor longus (addlong_r)",
                 "c": "psoas at 150 % (psoas_r)"}),
    Exercise("ch10.torque-between-nodes", 10, "Assistance between two nodes", "number",
             ch10_torque_between_nodes, unit="N m", rtol=0.005, mistakes=(
                 Mistake("per kg", "that is N m per kg: multiply by the body mass",
                         alternative="per kg"),
                 Mistake("node before", "that is the node before 45 %: between nodes the "
                         "profile is linear", alternative="node before"),
                 Mistake("node after", "that is the node after 45 %: between nodes the "
                         "profile is linear", alternative="node after"),
                 sign_flipped("give the plantarflexion torque, positive"))),
    Exercise("ch10.cost-penalty", 10, "The price of a costlier gait", "number",
             ch10_cost_penalty, unit="points", rtol=0.01, mistakes=(
                 Mistake("no weight", "that is the cost increase in %: each per cent costs "
                         "COT_WEIGHT points", alternative="no weight"),
                 Mistake("fraction", "that is a fraction: the score is in points (100 = "
                         "symmetry restored)", alternative="fraction"))),
    Exercise("ch10.rejected-submission", 10, "Which submission is rejected?", "choice",
             ch10_rejected_submission, unit="problems", options={
                 "a": "an exoskeleton peaking at 0.25 N m/kg",
                 "b": "soleus FES at amplitude 0.35 from 30 to 55 %",
                 "c": "gastrocnemius strength training, +20 %"}),
)
