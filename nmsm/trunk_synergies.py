"""Lower-back muscle activations estimated jointly with a synergy structure per body side
(dissertation section 4.2.4, second task): the sample subject has no EMG of the trunk.

The muscles of each side - the leg's and the lower back's (:mod:`nmsm.trunk_muscles`) -
are driven by ``k`` synergies (the reference found six per side),

.. math:: a_i(t) = \\sum_{p=1}^{k} w_{ip}\\, s_p(t), \\quad w_{ip} \\ge 0,\\;
          \\sum_i w_{ip} = 1,\\; s_p(t) \\ge 0,

with :math:`s_p` cubic B-splines of non-negative nodes. The weights and nodes of both
sides are chosen by IPOPT (:func:`nmsm.ncp.optimize_synergies`, random seeded restarts,
the best converged start kept) to

* track the lumbar and both legs' inverse-dynamics moments, the model moments
  :math:`M_j = \\sum_i r_{ij} F_i(a_i)` from rigid-tendon Hill muscles
  (:func:`nmsm.muscle.muscle_tendon_force`, as :mod:`nmsm.contralateral` computes the
  left leg's) with OpenSim's lengths and moment arms at the cycle's poses;
* track both legs' activations: the right leg's from the EMG-driven MTP, the left leg's
  from :func:`nmsm.contralateral.left_leg_from_mtp`;
* minimize the lower-back activations (the muscles without activation data).

:func:`estimate_trunk_synergies` solves it on any :class:`nmsm.ncp_data.NCPData` and
reports per joint the moment RMSE (N m) and R², and per side the VAF of the legs'
activations by the synergy-built ones (:class:`TrunkSynergyResult`, saved and loaded
through :mod:`nmsm.results`). :func:`trunk_data` assembles the sample subject's inputs,
:func:`sample_trunk_synergies` runs the chain from the right leg's MTP. Units: SI (s, m,
N, N m); activations 0-1.
"""
from __future__ import annotations

import time as _time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .errors import DataError, SettingsError
from .muscle import MuscleParameters
from .ncp import CostTerms, NCPResult, optimize_synergies
from .ncp_data import NCPData, default_groups
from .synergies import variance_accounted_for
from .trunk_muscles import LOWER_BACK_MUSCLES, LUMBAR_COORDINATES

#: Phase name of a saved estimate (``result.json``, :mod:`nmsm.results`).
PHASE = "trunk_synergies"
#: Synergies per side the reference found (dissertation section 4.2.4).
REFERENCE_SYNERGIES = 6
#: The reference's fit after this step: every joint moment RMSE below 4.7 N m, R² above 0.70.
REFERENCE_FIT = {"rmse": 4.7, "r_squared": 0.70}
#: Cost of the sample's estimate: allowable moment error (N m), activation tracking error
#: and lower-back activation (activation units), as in :class:`nmsm.ncp.CostTerms`.
SAMPLE_COSTS = dict(moment_allowable_error=2.0, activation_allowable_error=0.05,
                    minimization_allowable_value=0.1)


def combine_parameters(*parts: MuscleParameters) -> MuscleParameters:
    """One :class:`MuscleParameters` of the muscles of ``parts`` in order."""
    names = [n for p in parts for n in p.names]
    arrays = {key: np.concatenate([np.asarray(getattr(p, key), float) for p in parts])
              for key in MuscleParameters._ARRAYS}
    return MuscleParameters(names, **arrays)


def _r_squared(model, measured):
    ss = np.sum((measured - measured.mean()) ** 2)
    return float(1 - np.sum((model - measured) ** 2) / ss) if ss > 0 else float("nan")


@dataclass
class TrunkSynergyResult:
    """The joint estimate: ``synergies`` the synergy optimization
    (:class:`nmsm.ncp.NCPResult`: weights, synergy activations, activations, moments);
    per coordinate ``rmse`` (N m) and ``r_squared``; per side (``RightLeg``, ``LeftLeg``)
    ``vaf`` of the tracked (leg) activations by the synergy-built ones; ``lower_back``:
    muscle -> [mean, peak] activation; ``initial_rmse``: coordinate -> RMSE (N m) of the
    activations the step started from (the tracked activations; lower back 0), where
    known; ``seconds`` wall time of the restarts."""
    synergies: NCPResult
    rmse: dict
    r_squared: dict
    vaf: dict
    lower_back: dict
    initial_rmse: dict = field(default_factory=dict)
    seconds: float = 0.0
    info: dict = field(default_factory=dict)

    @property
    def n_synergies(self) -> int:
        return self.synergies.n_synergies

    @property
    def activations(self) -> pd.DataFrame:
        return self.synergies.activations

    def fit_table(self) -> pd.DataFrame:
        """One row per coordinate: RMSE (N m), R², and the starting RMSE where known."""
        table = pd.DataFrame({"rmse": pd.Series(self.rmse),
                              "r_squared": pd.Series(self.r_squared)})
        if self.initial_rmse:
            table["initial_rmse"] = pd.Series(self.initial_rmse)
        table.index.name = "coordinate"
        return table

    def meets_reference(self) -> bool:
        """Every joint moment RMSE < 4.7 N m and R² > 0.70 (:data:`REFERENCE_FIT`)."""
        return (max(self.rmse.values()) < REFERENCE_FIT["rmse"]
                and min(self.r_squared.values()) > REFERENCE_FIT["r_squared"])

    def save(self, folder) -> Path:
        """The synergy optimization into ``<folder>/synergies`` (.sto files), then
        ``<folder>/result.json`` with the fit."""
        from .results import write_metadata

        folder = Path(folder)
        self.synergies.save(folder / "synergies")
        return write_metadata(folder, PHASE, dict(
            rmse=self.rmse, r_squared=self.r_squared, vaf=self.vaf,
            lower_back=self.lower_back, initial_rmse=self.initial_rmse,
            seconds=self.seconds, info=self.info))

    @classmethod
    def load(cls, folder) -> "TrunkSynergyResult":
        """A saved estimate (DataError naming the folder or file when it is not one)."""
        from .results import read_metadata

        meta = read_metadata(folder, PHASE, "trunk synergy estimate")
        synergies = NCPResult.load(Path(folder) / "synergies")
        return cls(synergies, meta["rmse"], meta["r_squared"], meta["vaf"],
                   meta["lower_back"], meta.get("initial_rmse", {}), meta.get("seconds", 0.0),
                   meta.get("info", {}))


def estimate_trunk_synergies(data: NCPData, n_synergies: int = REFERENCE_SYNERGIES,
                             costs: CostTerms | dict | None = None, restarts: int = 3,
                             seed: int = 0, n_nodes: int = 21, groups: dict | None = None,
                             max_iterations: int = 1000, tolerance: float = 1e-8,
                             pennation: str = "constant_angle") -> TrunkSynergyResult:
    """Synergy weights and activations per side (module docstring) on ``data``: the muscles
    with activations in ``data.activations`` are tracked, the others (the lower back)
    minimized. ``groups`` (default: by name suffix, ``_r`` / ``_l``) are the sides;
    ``costs`` a :class:`nmsm.ncp.CostTerms` or its keyword arguments; ``restarts`` starts
    (the first from the NMF of the tracked activations, the others random, seeded by
    ``seed``). SettingsError when a muscle belongs to no side."""
    groups = dict(groups or default_groups(data.muscles))
    if "Trunk" in groups:
        raise SettingsError("trunk synergies: muscle(s) without a side suffix (_r/_l): "
                            + ", ".join(groups["Trunk"]))
    if isinstance(costs, dict):
        costs = CostTerms(**costs)
    t0 = _time.perf_counter()
    synergies = optimize_synergies(data, n_synergies=n_synergies, n_nodes=n_nodes,
                                   costs=costs or CostTerms(), groups=groups,
                                   restarts=restarts, seed=seed,
                                   max_iterations=max_iterations, tolerance=tolerance,
                                   pennation=pennation)
    seconds = _time.perf_counter() - t0
    model = synergies.model_moments.to_numpy(float)
    measured = data.inverse_dynamics_moments
    rmse = {c: float(np.sqrt(np.mean((model[:, j] - measured[:, j]) ** 2)))
            for j, c in enumerate(data.coordinates)}
    r_squared = {c: _r_squared(model[:, j], measured[:, j])
                 for j, c in enumerate(data.coordinates)}
    tracked = set(data.tracked_muscles)
    vaf = {}
    for side, muscles in groups.items():
        legs = [m for m in muscles if m in tracked]
        if legs:
            vaf[side] = variance_accounted_for(data.activations[legs].to_numpy(float),
                                               synergies.activations[legs].to_numpy(float))
    lower_back = {m: [float(synergies.activations[m].mean()),
                      float(synergies.activations[m].max())] for m in data.untracked_muscles}
    # the fit the step starts from: tracked activations as they are, the rest at 0
    from .ncp import model_moments

    start = np.zeros((len(data.time), len(data.muscles)))
    for j, m in enumerate(data.muscles):
        if m in tracked:
            start[:, j] = data.activations[m].to_numpy(float)
    before = model_moments(start, data, pennation)
    initial_rmse = {c: float(np.sqrt(np.mean((before[:, j] - measured[:, j]) ** 2)))
                    for j, c in enumerate(data.coordinates)}
    starts = synergies.metrics["starts"]
    return TrunkSynergyResult(
        synergies, rmse, r_squared, vaf, lower_back, initial_rmse, seconds,
        dict(n_synergies=int(n_synergies), restarts=int(restarts), seed=int(seed),
             converged_starts=sum(s["status"] in ("Solve_Succeeded",
                                                  "Solved_To_Acceptable_Level")
                                  for s in starts),
             groups={g: list(m) for g, m in groups.items()}))


# ------------------------------------------------------------------ the sample subject
def trunk_data(mtp_result, right_parameters: MuscleParameters, left_estimate, model_path=None,
               joint_moments=None) -> NCPData:
    """The sample's inputs on the MTP result's cycle: the right leg's muscles (the MTP
    result's activations and calibrated parameters, :class:`nmsm.mtp.MTPResult` with the
    model's ``right_parameters``), the left leg's (``left_estimate``, a
    :class:`nmsm.contralateral.LeftLegEstimate`, with the transferred parameters) and the
    lower back's (:data:`nmsm.trunk_muscles.LOWER_BACK_MUSCLES`, no activation data); the
    coordinates of both legs and the lumbar joint; lengths and moment arms from OpenSim on
    ``model_path`` (default :func:`nmsm.trunk_muscles.sample_model`) at the cycle's poses
    (``IKData/gait_1.sto``); inverse-dynamics moments ``IDData/gait_1.sto`` (or
    ``joint_moments``: a DataFrame of ``<coordinate>_moment`` columns)."""
    from . import io
    from .contralateral import transfer_parameters
    from .datasets import uf_subject_3
    from .model import Model
    from .trunk_muscles import sample_model

    root = uf_subject_3()
    model_path = Path(model_path or sample_model())
    time = np.asarray(mtp_result.time, float)
    if (len(left_estimate.time) != len(time)
            or not np.allclose(left_estimate.time, time, atol=1e-6)):
        raise DataError(f"left-leg estimate frames ({len(left_estimate.time)}) are not the "
                        f"MTP result's ({len(time)}, {time[0]:.4f}-{time[-1]:.4f} s)")
    right = mtp_result.muscle_parameters(right_parameters)
    left = transfer_parameters(right)
    if list(left.names) != list(left_estimate.muscles):
        raise DataError("left-leg estimate muscles differ from the MTP result's mirrored: "
                        f"{left_estimate.muscles[:3]}... vs {list(left.names)[:3]}...")
    back = MuscleParameters.from_osim(model_path, list(LOWER_BACK_MUSCLES))
    parameters = combine_parameters(right, left, back)
    coordinates = (list(mtp_result.coordinates) + list(left_estimate.coordinates)
                   + list(LUMBAR_COORDINATES))
    model = Model.load(model_path)
    ik_path = root / "preprocessed" / "IKData" / "gait_1.sto"
    kinematics = io.on_frames(io.read_storage(ik_path, model=str(model_path),
                                              to_radians=True), time, ik_path)
    lengths, arms = model.muscle_geometry(model.poses(kinematics), list(parameters.names),
                                          coordinates)
    id_path = root / "preprocessed" / "IDData" / "gait_1.sto"
    if joint_moments is None:
        joint_moments = io.read_storage(id_path)
    else:
        id_path = "joint_moments"
    measured = io.pick_columns(io.on_frames(joint_moments, time, id_path), coordinates,
                               id_path, suffixes=("_moment",))
    index = pd.Index(time, name="time")
    activations = pd.concat(
        [pd.DataFrame(np.clip(np.asarray(mtp_result.activations, float), 0.0, 1.0),
                      index=index, columns=list(right.names)),
         pd.DataFrame(np.clip(left_estimate.activations, 0.0, 1.0), index=index,
                      columns=list(left.names))], axis=1)
    return NCPData(time, list(parameters.names), coordinates, lengths,
                   np.gradient(lengths, time, axis=0), arms, measured, parameters,
                   activations, source={"model": str(model_path),
                                        "right_leg": "EMG-driven MTP",
                                        "left_leg": "nmsm.contralateral estimate",
                                        "lower_back": "no data (minimized)"})


def sample_trunk_synergies(n_synergies: int = REFERENCE_SYNERGIES, restarts: int = 3,
                           seed: int = 0, costs: dict | None = None, chain=None,
                           model_path=None) -> tuple:
    """The sample subject's estimate: :func:`nmsm.contralateral.sample_left_leg` (or
    ``chain`` = ``(LeftLegEstimate, MTPResult, right-leg model parameters)`` from an
    earlier run), :func:`trunk_data`, then :func:`estimate_trunk_synergies` with
    :data:`SAMPLE_COSTS` updated by ``costs``. The left leg's moment RMSEs of the first
    task are kept in ``info["left_leg_rmse_before"]``.

    Returns ``(TrunkSynergyResult, LeftLegEstimate, MTPResult)``."""
    from . import mtp
    from .contralateral import sample_left_leg
    from .datasets import uf_subject_3

    if chain is None:
        left_estimate, mtp_result = sample_left_leg()
        scaled = uf_subject_3() / "models" / "UF_Subject_3_Scaled.osim"
        right_parameters = MuscleParameters.from_osim(
            scaled, list(mtp.read_osim_groups(scaled)["right_leg"]))
    else:
        left_estimate, mtp_result, right_parameters = chain
    data = trunk_data(mtp_result, right_parameters, left_estimate, model_path)
    result = estimate_trunk_synergies(data, n_synergies, {**SAMPLE_COSTS, **(costs or {})},
                                      restarts=restarts, seed=seed)
    result.info["left_leg_rmse_before"] = dict(left_estimate.rmse)
    result.info["left_leg_r_squared_before"] = dict(left_estimate.r_squared)
    return result, left_estimate, mtp_result
