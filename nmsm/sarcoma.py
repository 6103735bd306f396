"""The pelvic sarcoma study (dissertation chapter 4): internal hemipelvectomy with a custom
prosthesis, operated-side psoas strength 0 / 50 / 100 / 150 %.

The reference personalizes a full-body model, reconstructs the pelvis and hip with a
prosthesis reproducing the bony anatomy (the skeleton is unchanged), removes the lower
back and hip muscles of its Table 4.2 on the operated side and predicts post-surgery
walking with a free-final-time, synergy-driven design problem: the pre-surgery synergy
vectors stay fixed, the synergy activations change as little as possible, the walking
speed stays the pre-surgery one, activations lie in [0, 1]; otherwise the problem is the
verification problem. Outcomes: stride length and time, cadence, stance width, spatial and
temporal symmetry, metabolic cost (Bhargava) and cost of transport.

Here (sample subject), chapter 9's study: only the right leg has EMG and muscles, so the
right side is the operated side; the model's lumbar joint is torque-driven (no trunk
muscles), so the trunk removals of Table 4.2 cannot be represented and the lumbar torques
stay ideal. The full-body model (:mod:`nmsm.sarcoma_actuation`: both legs and the lower
back synergy-driven) is operated on the left, as the reference did:
:func:`resected_muscles` ``("l")`` (the hip muscles below and the left erector spinae) and
``psoas_l`` scaled (the ``psoas`` argument of :func:`post_surgery_actuation` and
:func:`surgery_scales`; :func:`nmsm.sarcoma_actuation.full_body_setup` for the sweep).

Resected muscles (:data:`RESECTED_MUSCLES`). The text of Table 4.2 marks the removed
muscles in bold, which the text extraction lost; the set is reconstructed from the
chapter: "the lower back and hip muscles" attached to the resected ilium, operated-side
hip flexion, abduction and internal rotation moments close to zero, hip extension
unchanged, hip adduction moment increased, and soleus, lateral gastrocnemius and
piriformis still active on the operated side. Hence removed: iliacus, gluteus medius and
minimus (all heads), tensor fasciae latae, sartorius and rectus femoris (origins on the
iliac crest / anterior spines), plus the trunk muscles quadratus lumborum, multifidus and
erector spinae (absent from this model). Kept: gluteus maximus, the hamstrings, the
adductors, pectineus, gracilis, the short external rotators, psoas (the studied muscle,
scaled) and everything below the hip.

Treadmill: the sample trial is on a treadmill, so the pelvis hardly advances. Positions
are taken in the belt frame, ``x_belt = x_ground + v_belt (t - t_0)`` (belt moving
backwards at ``v_belt``, 1.4 m/s in the sample GCP settings): step length = fore-aft
distance from the trailing to the leading heel at the leading heel's strike in the belt
frame (the same as in ground: both heels are taken at one instant), stride length = sum
of the two step lengths (a heel's belt-frame travel between its strikes when the heel
stays on the belt through stance; shorter in real gait, the trailing heel having lifted at
the opposite strike); ``speed`` = stride length / stride time. The distance walked in one
cycle, for the cost of transport, is the pelvis' belt-frame travel ``travel_distance =
v_belt T + pelvis advance`` (``travel_speed`` = it / T; the design keeps the pelvis'
mean speed, so this is the pre-surgery speed). Events come from the predicted vertical
ground reactions (threshold 20 N). With free (tracked) ground reactions the
treatment-optimization problems keep the measured contact phases (reactions zero where the
measured force is below the threshold), so the step times scale with the cycle time and the
temporal symmetry cannot change; with modeled foot contact (``run_study(..., contact=...)``,
the personalized spring grids of GCP, as the reference's prediction) the reactions follow
from the feet's motion, so contact phases, step times and temporal symmetry may change.
Units: SI (m, s, J, J/kg/m), cadence in steps/min.
"""
from __future__ import annotations

import json
import time as _time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from . import gait
from .errors import DataError, ModelError, SettingsError, SolverError
from .results import read_metadata, write_metadata
from .runtime import atomic_write, lock_folder, progress, write_json

#: Table 4.2 muscle (removed on the operated side) -> this model's right-leg muscles.
RESECTION_TABLE = {
    "Iliacus": ["iliacus_r"],
    "Gluteus Medius (anterior, middle, posterior)": ["glmed1_r", "glmed2_r", "glmed3_r"],
    "Gluteus Minimus (anterior, middle, posterior)": ["glmin1_r", "glmin2_r", "glmin3_r"],
    "Tensor Fascia Latae": ["tfl_r"],
    "Sartorius": ["sart_r"],
    "Rectus Femoris": ["recfem_r"],
    "Quadratus Lumborum": [],
    "Multifidus (most branches)": [],
    "Erector Spinae (most branches)": [],
}
#: Removed muscles of the table that this model does not have (lumbar joint torque-driven).
ABSENT_MUSCLES = [k for k, v in RESECTION_TABLE.items() if not v]
#: The model's right-leg muscles removed by the surgery.
RESECTED_MUSCLES = [m for v in RESECTION_TABLE.values() for m in v]
PSOAS = "psoas_r"
PSOAS_STRENGTHS = (0.0, 0.5, 1.0, 1.5)
#: Treadmill belt speed of the sample trial (m/s; the GCP settings' belt speed).
BELT_SPEED = 1.4
#: Vertical-force threshold (N) of the gait events with modeled foot contact: at a coarse
#: mesh the spring grids let a swinging foot scuff the belt (up to ~100 N over a node or
#: two on the sample), which a 20 N threshold would count as steps.
CONTACT_EVENT_THRESHOLD = 100.0
#: Phase name in the metadata of a saved study (``result.json``, :mod:`nmsm.results`).
PHASE = "sarcoma"
#: Muscle-actuated coordinates of the study (the others stay torque-driven).
MUSCLE_COORDINATES = ("hip_flexion_r", "knee_angle_r", "ankle_angle_r")


def resection_table() -> pd.DataFrame:
    """Table 4.2's removed muscles and the model muscles they map to (one row each)."""
    rows = [dict(reference_muscle=k, model_muscles=", ".join(v) if v else "(not in model)")
            for k, v in RESECTION_TABLE.items()]
    rows.append(dict(reference_muscle="Psoas (studied)", model_muscles=f"{PSOAS} (scaled)"))
    return pd.DataFrame(rows)


#: Lower-back muscles of the lower-back model (:mod:`nmsm.trunk_muscles`) removed with the
#: operated side's ilium: erector spinae (Table 4.2's "Erector Spinae*", most branches).
RESECTED_LOWER_BACK = ("ercspn",)
#: Lower-back muscles of that model kept on the operated side: internal and external oblique.
KEPT_LOWER_BACK = ("intobl", "extobl")
SIDES = ("r", "l")


def psoas_muscle(side="r") -> str:
    """The psoas of ``side`` ('r' or 'l'; SettingsError otherwise)."""
    if side not in SIDES:
        raise SettingsError(f"side must be 'r' or 'l', got {side!r}")
    return f"psoas_{side}"


def resected_muscles(side="l", lower_back=True) -> list:
    """The muscles removed on the operated ``side`` ('r' or 'l') of the full-body model
    (:mod:`nmsm.sarcoma_actuation`): the hip muscles of :data:`RESECTED_MUSCLES` (Table
    4.2 as reconstructed in the module docstring) of that side, then, with ``lower_back``,
    that side's erector spinae (:data:`RESECTED_LOWER_BACK`).

    Trunk muscles. The reference removes "the lower back and hip muscles" attached to the
    resected ilium and marks with "*A few branches of these muscles remain" exactly two
    trunk muscles of Table 4.2, multifidus and erector spinae: removed, most branches.
    Quadratus lumborum (iliac crest to the twelfth rib and lumbar transverse processes)
    is removed too (module docstring). Of these the lower-back model has the erector
    spinae only (one straight path per side, pelvis to torso), so the whole ``ercspn``
    of the side is removed (all branches: a few remain in the reference). The internal
    and external obliques (:data:`KEPT_LOWER_BACK`) are kept: the reference lists them
    among the spine model's muscles but, searched for "oblique", its text names them
    only in that list and in Table 4.2, never among the removed or the "lower back"
    muscles, and gives them no "*"; they are abdominal-wall muscles, which the
    reconstruction reattaches. Both choices are assumptions (the table's bold marks are
    lost). The psoas (:func:`psoas_muscle`) is not listed: it is scaled."""
    if side not in SIDES:
        raise SettingsError(f"side must be 'r' or 'l', got {side!r}")
    names = [m[:-2] + "_" + side for m in RESECTED_MUSCLES]
    if lower_back:
        names += [f"{m}_{side}" for m in RESECTED_LOWER_BACK]
    return names


def post_surgery_actuation(muscles, psoas_strength=1.0, resected=None, psoas=PSOAS):
    """The post-surgery :class:`nmsm.ocp.MuscleActuation`: ``resected`` muscles (default
    :data:`RESECTED_MUSCLES`) removed (strength 0, passive force included), the ``psoas``
    muscle's (default :data:`PSOAS`, the right; ``psoas_muscle("l")`` for the left study)
    maximum isometric force scaled by ``psoas_strength`` (0 = removed). Synergy vectors
    and the other muscles unchanged. Unknown names raise :class:`ModelError` naming them."""
    resected = list(RESECTED_MUSCLES if resected is None else resected)
    names = muscles.muscle_names
    unknown = [m for m in resected + [psoas] if m not in names]
    if unknown:
        raise ModelError(f"resection: muscle(s) {', '.join(unknown)} not in the muscle set "
                         f"({', '.join(names)})")
    if psoas in resected:
        raise SettingsError(f"{psoas} is the studied muscle: scale it with psoas_strength, "
                            "do not list it as resected")
    psoas_strength = float(psoas_strength)
    if not (np.isfinite(psoas_strength) and psoas_strength >= 0):
        raise SettingsError(f"psoas_strength must be finite and >= 0, got {psoas_strength}")
    return muscles.with_strength(surgery_scales(psoas_strength, resected, psoas))


def surgery_scales(psoas_strength=1.0, resected=None, psoas=PSOAS) -> dict:
    """{muscle: strength scale} of the surgery: 0 for the resected, ``psoas_strength``
    for the ``psoas`` muscle (default the right, :data:`PSOAS`)."""
    resected = list(RESECTED_MUSCLES if resected is None else resected)
    return {**{m: 0.0 for m in resected}, psoas: float(psoas_strength)}


# ------------------------------------------------------------------ pre-surgery muscles
@dataclass
class WholeLegControl:
    """Whole-right-leg synergy control: the actuation, its synergy activations (DataFrame
    on the cycle's time) and how it was made (``info``)."""
    muscles: object
    synergy_activations: pd.DataFrame
    info: dict = field(default_factory=dict)


def whole_leg_actuation(n_synergies=5, n_samples=400, max_degree=4, mtp_iterations=25,
                        coordinates=MUSCLE_COORDINATES) -> WholeLegControl:
    """The 43 right-leg muscles of ``UF_Subject_3_Scaled.osim`` on ``coordinates``.

    Surrogate over the six right-leg coordinates (``n_samples`` OpenSim poses, degree <=
    ``max_degree``); the whole-leg EMG-driven MTP of chapter 3 (:func:`nmsm.samples.
    whole_leg_setup`, ``mtp_iterations``, synergy excitations only for the muscles without
    EMG) gives calibrated parameters and activations (clipped to [0, 1]); NCP's NMF of
    those activations gives ``n_synergies`` fixed synergy vectors and their activations."""
    from . import io, mtp, samples, synergies
    from .datasets import uf_subject_3
    from .ocp import MuscleActuation
    from .surrogate import fit_surrogate

    root = uf_subject_3()
    model = root / "models" / "UF_Subject_3_Scaled.osim"
    muscles = list(mtp.read_osim_groups(model)["right_leg"])
    ik = io.read_storage(root / "preprocessed" / "IKData" / "gait_1.sto", model=str(model),
                         to_radians=True)
    t0 = _time.perf_counter()
    surrogate = fit_surrogate(model, muscles, list(samples.WHOLE_LEG_COORDINATES), ik,
                              n_samples=n_samples, max_degree=max_degree, show_progress=False)
    t_sur = _time.perf_counter() - t0
    setup = samples.whole_leg_setup(model, root / "preprocessed", surrogate, ik,
                                max_iterations=mtp_iterations, residual_excitations=False)
    result = mtp.personalize(setup.trial, setup.params, setup.emg_map, setup.options,
                           progress=False)
    activations = np.clip(np.asarray(result.activations, float), 0.0, 1.0)
    factorization = synergies.nmf(activations, n_synergies, restarts=5)
    parameters = result.muscle_parameters(setup.params)
    actuation = MuscleActuation(list(coordinates), surrogate, parameters,
                                factorization.weights)
    commands = pd.DataFrame(factorization.synergy_activations,
                            index=pd.Index(np.asarray(setup.trial.time, float), name="time"),
                            columns=[f"synergy_{k + 1}" for k in range(n_synergies)])
    info = dict(n_muscles=len(muscles), n_synergies=n_synergies, nmf_vaf=factorization.vaf,
                mtp_rmse={k: float(v) for k, v in result.rmse.items()},
                surrogate_seconds=t_sur, surrogate_samples=n_samples, max_degree=max_degree,
                mtp_iterations=mtp_iterations)
    return WholeLegControl(actuation, commands, info)


# --------------------------------------------------------------------------- outcomes
def _events(time, force, threshold, min_phase=0.0):
    """Heel strikes and toe-offs of a periodic vertical force (two cycles searched).
    Contact or swing phases shorter than ``min_phase`` (s) are merged into their
    neighbours (a brief dip below the threshold right after touch-down, a brief touch in
    swing); the earliest strike of a merged stance and its last toe-off remain."""
    T = time[-1] - time[0]
    t2 = np.r_[time[:-1], time + T]
    f2 = np.r_[force[:-1], force]
    strikes, offs = gait.contact_events(t2, f2, threshold)
    if min_phase > 0:
        events = sorted([(float(t), 1) for t in strikes] + [(float(t), -1) for t in offs])
        changed = True
        while changed:
            changed = False
            for k in range(len(events) - 1):
                if events[k + 1][0] - events[k][0] < min_phase:
                    del events[k:k + 2]
                    changed = True
                    break
        strikes = np.array([t for t, kind in events if kind == 1])
        offs = np.array([t for t, kind in events if kind == -1])
    return strikes, offs


def treadmill_gait_measures(time, heel_position: dict, vertical_force: dict, pelvis_position,
                            belt_speed=BELT_SPEED, operated_side="r", threshold=20.0,
                            forward_axis=0, lateral_axis=2, min_phase=0.1) -> dict:
    """Spatiotemporal measures of one periodic treadmill cycle (see the module docstring).

    ``time`` (n,) s over one cycle (last = first + stride time); ``heel_position``:
    {'r','l'}: (n, 3) m in ground; ``vertical_force``: {'r','l'}: (n,) N;
    ``pelvis_position`` (n, 3) m. The cycle is repeated once (the forward positions shifted
    by their advance over the cycle) so that every event is found; the measures are those
    of :func:`nmsm.gait.cycle_measures` for the cycle starting at the first operated-side
    heel strike, in the belt frame. Events: the vertical force crossing ``threshold`` (N);
    a stance or swing phase shorter than ``min_phase`` (s) is merged into its neighbours
    (modeled contact at a coarse mesh can touch down lightly, dip below the threshold for
    a node and then load; a foot's stance and swing last 0.3 s or more in walking)."""
    time = np.asarray(time, float)
    T = float(time[-1] - time[0])
    if not T > 0:
        raise DataError("treadmill_gait_measures: time must increase")
    pelvis = np.asarray(pelvis_position, float)
    advance = np.zeros(3)
    advance[forward_axis] = pelvis[-1, forward_axis] - pelvis[0, forward_axis]
    t2 = np.r_[time[:-1], time + T]

    def two(p):
        p = np.asarray(p, float)
        return np.vstack([p[:-1], p + advance])

    belt = np.zeros((len(t2), 3))
    belt[:, forward_axis] = belt_speed * (t2 - time[0])
    heel = {s: two(heel_position[s]) + belt for s in gait.SIDES}
    strikes, offs = {}, {}
    for s in gait.SIDES:
        strikes[s], offs[s] = _events(time, np.asarray(vertical_force[s], float), threshold,
                                      min_phase)
    first = [t for t in strikes[operated_side] if time[0] - 1e-9 <= t < time[0] + T - 1e-9]
    if not first:
        raise DataError(f"no '{operated_side}' heel strike found in the cycle "
                        f"{time[0]:.3f}-{time[-1]:.3f} s")
    hs = float(first[0])
    events = gait.CycleEvents.from_contacts(operated_side, hs, hs + T, strikes, offs)
    out = gait.cycle_measures(t2, heel, events, two(pelvis) + belt,
                              affected_side=operated_side, forward_axis=forward_axis,
                              lateral_axis=lateral_axis)
    out["belt_speed"] = float(belt_speed)
    out["travel_distance"] = float(belt_speed * T + advance[forward_axis])
    out["travel_speed"] = out["travel_distance"] / T
    return out


def result_gait_measures(result, belt_speed=BELT_SPEED, operated_side="r",
                         threshold=20.0) -> dict:
    """:func:`treadmill_gait_measures` of a treatment-optimization result: heels = the
    calcn bodies' origins (OpenSim, via the worker), forces = the result's ground
    reactions on calcn_r / calcn_l."""
    from .model import Model
    from .ocp import TorqueDrivenModel

    model = TorqueDrivenModel(result.model, result.load_bodies)
    q_full, _, _ = model.full(result.coordinates, result.speeds, result.accelerations)
    frames = Model.load(result.model).body_transforms(q_full, ["calcn_r", "calcn_l", "pelvis"])
    forces = {}
    for side in gait.SIDES:
        body = f"calcn_{side}"
        if body not in result.load_bodies:
            raise DataError(f"the result has no ground reactions on {body} "
                            f"(loaded bodies: {', '.join(result.load_bodies)})")
        k = result.load_bodies.index(body)
        forces[side] = result.ground_reactions[:, 6 * k + 1]
    return treadmill_gait_measures(result.time, {"r": frames[:, 0, :3, 3],
                                                 "l": frames[:, 1, :3, 3]},
                                   forces, frames[:, 2, :3, 3], belt_speed, operated_side,
                                   threshold)


def result_metabolics(result, muscles, body_mass, distance, model="B04") -> dict:
    """Metabolic cost of one cycle of a synergy-driven result (:mod:`nmsm.metabolics`,
    rigid tendons, excitation = activation): the modelled (operated) leg's muscles plus
    basal, J, and the cost of transport (J/kg/m) over ``distance`` (m). Removed muscles
    (strength 0) are left out; a scaled muscle's force and mass are scaled."""
    from . import metabolics as M

    cols = [result.coordinate_names.index(c) for c in muscles.surrogate.coordinate_names]
    geometry = muscles.surrogate.casadi_functions()["geometry"].map(len(result.time))
    length, _, velocity = geometry(result.coordinates[:, cols].T, result.speeds[:, cols].T)
    length, velocity = np.asarray(length).T, np.asarray(velocity).T
    strength = muscles.strength_vector()
    present = np.flatnonzero(strength > 0)
    p = muscles.parameters.subset([muscles.muscle_names[i] for i in present])
    scale = strength[present]
    mass = M.muscle_mass(p.max_isometric_force, p.optimal_fiber_length) * scale
    scaled = type(p)(**{**{k: getattr(p, k) for k in p._ARRAYS}, "names": list(p.names),
                        "max_isometric_force": p.max_isometric_force * scale})
    activation = np.clip(np.asarray(result.activations)[:, present], 0.0, 1.0)
    out = M.cost_of_transport_by_model(result.time, activation, activation,
                                       length[:, present], velocity[:, present], scaled,
                                       body_mass, distance, legs=1, mass=mass,
                                       models={model: M.MODELS[model]})
    s, _ = out[model]
    return dict(metabolic_cost=float(s["energy_muscles"] + s["energy_basal"]),
                metabolic_cost_muscles=float(s["energy_muscles"]),
                cost_of_transport=float(s["cot_estimate"]), energy_model=model)


def outcomes(result, muscles, body_mass, belt_speed=BELT_SPEED, operated_side="r",
             threshold=20.0) -> dict:
    """Every outcome of one case: gait measures (events at the vertical force
    ``threshold``, N), metabolics, peak activations."""
    g = result_gait_measures(result, belt_speed, operated_side, threshold)
    m = result_metabolics(result, muscles, body_mass, g["travel_distance"])
    peaks = dict(zip(result.muscle_names, np.asarray(result.activations).max(axis=0)))
    keep = ("stride_length", "stride_time", "cadence", "speed", "travel_distance",
            "travel_speed", "stance_width",
            "spatial_symmetry", "temporal_symmetry", f"step_length_{operated_side}",
            f"step_length_{'l' if operated_side == 'r' else 'r'}")
    out = {k: float(g[k]) for k in keep}
    out.update(m)
    out.update({f"peak_activation_{k}": float(v) for k, v in peaks.items()})
    return out


# ------------------------------------------------------------------------------ study
@dataclass
class StudyResult:
    """Converged cases {psoas strength: result}, their outcomes table (rows = cases,
    ``pre-surgery`` first) and the cases that did not converge {strength: message}."""
    cases: dict
    table: pd.DataFrame
    failed: dict
    seconds: dict

    def save(self, folder) -> Path:
        """Write ``outcomes.csv`` (the table) and, last, ``result.json`` (:mod:`nmsm.results`,
        phase ``sarcoma``: outcomes, failed cases and their messages, seconds per case)
        into ``folder``; the cases' own results are in their :func:`case_folder`."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        with atomic_write(folder / "outcomes.csv") as fh:
            self.table.to_csv(fh)
        write_metadata(folder, PHASE, dict(
            outcomes={str(k): v for k, v in self.table.to_dict(orient="index").items()},
            failed={str(k): v for k, v in self.failed.items()},
            seconds={str(k): v for k, v in self.seconds.items()}))
        return folder

    @classmethod
    def load(cls, folder) -> "StudyResult":
        """Read a study written by :meth:`save` with its converged cases (each case's
        result from its :func:`case_folder`, :func:`nmsm.ocp.load_result`); DataError
        naming the folder or file when it is missing, corrupt or another phase's."""
        from . import ocp

        # studies never had a metadata file before result.json: no legacy name
        meta = read_metadata(folder, PHASE, "sarcoma study result", legacy=())
        table = pd.DataFrame.from_dict(meta["outcomes"], orient="index")
        seconds = {float(k): v for k, v in meta["seconds"].items()}
        cases = {s: ocp.load_result(case_folder(folder, s)) for s in seconds}
        return cls(cases, table, {float(k): v for k, v in meta["failed"].items()}, seconds)


def _case_record(marker: Path) -> dict:
    """The ``case.json`` of a case folder (:func:`run_study`); DataError naming it when it
    is not a JSON object. (The case folder's ``result.json`` is the design result's, so
    the case's own record has its own name.)"""
    try:
        record = json.loads(marker.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"corrupt case record ({exc}); delete it to recompute the case",
                        path=marker) from None
    if not isinstance(record, dict):
        raise DataError("corrupt case record (a JSON object expected); delete it to "
                        "recompute the case", path=marker)
    return record


def case_folder(results_dir, psoas_strength) -> Path:
    return Path(results_dir) / f"psoas_{round(100 * float(psoas_strength)):03d}"


def run_study(model, data, reference, muscles, body_mass, strengths=PSOAS_STRENGTHS,
              results_dir=None, resected=None, design=None, belt_speed=BELT_SPEED,
              show_progress=True, outcome_function=None, contact=None,
              event_threshold=None, **design_options) -> StudyResult:
    """The post-surgery predictions over ``strengths`` (psoas scales).

    ``reference``: the pre-surgery synergy-driven tracking (:func:`nmsm.ocp.track`),
    ``muscles`` its :class:`MuscleActuation`. Each case is :func:`nmsm.ocp.design` with
    the resected muscles removed and psoas scaled, warm-started from the reference,
    ``design_options`` passed on. With ``results_dir`` every case has its folder
    (:func:`case_folder`; the design result plus ``case.json``); a finished case (its
    ``case.json`` says converged) is loaded, not recomputed; the folder is claimed for this
    run (:func:`nmsm.runtime.lock_folder`: a second run into it is refused, a killed run's
    lock and temporary files are cleared). A case that does not
    converge (:class:`SolverError`) is listed in ``failed`` and left out of the table.
    ``design``, ``outcome_function``: the design function and the outcomes of one result
    (defaults :func:`nmsm.ocp.design`, :func:`outcomes`).

    ``contact``: modeled foot contact (:class:`nmsm.ocp.ContactModel`, or GCP results), passed
    on to the design; ``reference`` must then be a modeled-contact synergy-driven tracking
    (``track(..., contact=..., muscles=...)``). ``case.json`` records whether a case used
    modeled contact, and a finished case is reused only by a study of the same kind.
    ``event_threshold`` (N) of the default outcomes' gait events: default 20 N with free
    reactions, :data:`CONTACT_EVENT_THRESHOLD` with modeled contact."""
    from . import ocp

    design = ocp.design if design is None else design
    modeled = contact is not None
    if outcome_function is None:
        threshold = float(event_threshold if event_threshold is not None else
                          CONTACT_EVENT_THRESHOLD if modeled else 20.0)

        def outcome_function(result, muscles, body_mass, belt_speed):
            return outcomes(result, muscles, body_mass, belt_speed, threshold=threshold)
    strengths = [float(s) for s in strengths]
    if modeled:
        design_options = dict(design_options, contact=contact)
    if results_dir is not None:
        # one run per study folder; a killed run's lock is taken over and its
        # temporary files (in the case folders too) removed
        lock_folder(results_dir)
    rows = {"pre-surgery": outcome_function(reference, muscles, body_mass, belt_speed)}
    cases, failed, seconds = {}, {}, {}
    for s in progress(strengths, desc="psoas strengths", disable=not show_progress):
        folder = case_folder(results_dir, s) if results_dir is not None else None
        marker = folder / "case.json" if folder is not None else None
        if marker is not None and marker.is_file():
            meta = _case_record(marker)
            if meta.get("converged") and bool(meta.get("modeled_contact", False)) == modeled:
                cases[s] = ocp.load_result(folder)
                rows[f"psoas {100 * s:.0f} %"] = meta["outcomes"]
                seconds[s] = meta.get("seconds", 0.0)
                continue
        post = post_surgery_actuation(muscles, s, resected)
        t0 = _time.perf_counter()
        try:
            result = design(model, data, reference, muscles=muscles,
                            strength=surgery_scales(s, resected), results_dir=folder,
                            show_progress=False, **design_options)
        except SolverError as exc:
            failed[s] = str(exc)
            if marker is not None:
                write_json(marker, dict(psoas_strength=s, converged=False, message=str(exc),
                                        modeled_contact=modeled))
            continue
        seconds[s] = _time.perf_counter() - t0
        cases[s] = result
        row = outcome_function(result, post, body_mass, belt_speed)
        row.update(iterations=int(result.solver.get("iterations", -1)),
                   max_constraint_violation=float(result.solver.get(
                       "max_constraint_violation", np.nan)))
        rows[f"psoas {100 * s:.0f} %"] = row
        if marker is not None:
            write_json(marker, dict(psoas_strength=s, converged=True, outcomes=row,
                                    seconds=seconds[s], solver=result.solver,
                                    modeled_contact=modeled))
    study = StudyResult(cases, pd.DataFrame.from_dict(rows, orient="index"), failed, seconds)
    if results_dir is not None:
        study.save(results_dir)
    return study
