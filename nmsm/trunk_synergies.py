"""Lower-back muscle activations estimated jointly with a synergy structure per body side
(dissertation section 4.2.4, second task): the sample subject has no EMG of the trunk.

The muscles of each side - the leg's and the lower back's (:mod:`nmsm.trunk_muscles`) -
are driven by ``k`` synergies (the reference found six per side),

.. math:: a_i(t) = \\sum_{p=1}^{k} w_{ip}\\, s_p(t), \\quad w_{ip} \\ge 0,\\;
          \\sum_i w_{ip} = 1,\\; s_p(t) \\ge 0,

with :math:`s_p` cubic B-splines of non-negative nodes. The weights and nodes of both
sides are chosen by IPOPT (the cost of :func:`nmsm.ncp.optimize_synergies`, built from
matrix products since the tendon forces are affine in activation; random seeded
restarts, the best converged start kept) to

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
from .ncp import CostTerms, NCPResult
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


#: IPOPT statuses whose iterate counts as a solution.
CONVERGED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


def _sides(data: NCPData, groups: dict | None) -> dict:
    groups = {str(g): list(m) for g, m in dict(groups or default_groups(data.muscles)).items()}
    if "Trunk" in groups:
        raise SettingsError("trunk synergies: muscle(s) without a side suffix (_r/_l): "
                            + ", ".join(groups["Trunk"]))
    listed = [m for ms in groups.values() for m in ms]
    unknown = [m for m in listed if m not in data.muscles]
    missing = [m for m in data.muscles if m not in listed]
    if unknown or missing or len(listed) != len(set(listed)):
        raise SettingsError("trunk synergies: every muscle must belong to exactly one side; "
                            f"unknown: {', '.join(unknown) or '-'}, without a side: "
                            f"{', '.join(missing) or '-'}")
    return groups


def _start(data, groups, k, basis, rng, from_nmf, nmf_restarts, seed):
    """Weights (k, m) and nodes (n_nodes, k) per side (:func:`nmsm.ncp.group_starts`)."""
    from .ncp import group_starts

    return group_starts(data, groups, k, basis, rng, from_nmf, nmf_restarts, seed)


def estimate_trunk_synergies(data: NCPData, n_synergies: int = REFERENCE_SYNERGIES,
                             costs: CostTerms | dict | None = None, restarts: int = 3,
                             seed: int = 0, n_nodes: int = 21, groups: dict | None = None,
                             max_iterations: int = 1000, tolerance: float = 1e-8,
                             pennation: str = "constant_angle",
                             nmf_restarts: int = 10,
                             max_activation: float | None = None) -> TrunkSynergyResult:
    """Synergy weights and activations per side (module docstring) on ``data``: the muscles
    with activations in ``data.activations`` are tracked, the others (the lower back)
    minimized. ``groups`` (default: by name suffix, ``_r`` / ``_l``) are the sides;
    ``costs`` a :class:`nmsm.ncp.CostTerms` (or its keyword arguments): the terms and
    allowable errors of :func:`nmsm.ncp.optimize_synergies`, each a mean over frames;
    ``restarts`` starts (the first from the NMF of the tracked activations, the others
    random, seeded by ``seed``), the best converged one kept. Synergy activations are
    cubic B-splines of ``n_nodes`` non-negative nodes. Lengths and velocities are data,
    so each tendon force is affine in activation, ``F = A(t) a + P(t)``, and the problem
    is built from matrix products (CasADi MX). ``max_activation`` (e.g. 1, the bound of the
    treatment-optimization problems; default none): every muscle's activation stays at or
    below it, imposed on the spline nodes' activations ``B W`` (the B-spline basis is
    non-negative and sums to 1, so the activation between nodes cannot exceed the nodes').
    SettingsError when a muscle belongs to no
    side or a side has fewer muscles than synergies; SolverError when no start converges."""
    import casadi as ca

    from . import ipopt
    from .errors import SolverError
    from .muscle import muscle_tendon_force
    from .ncp import bspline_basis

    groups = _sides(data, groups)
    if isinstance(costs, dict):
        costs = CostTerms(**costs)
    costs = costs or CostTerms()
    if costs.moment_rmse_limit is not None:
        raise SettingsError("trunk synergies: moment_rmse_limit is not a term of this "
                            "problem (use moment_allowable_error)")
    k = int(n_synergies)
    for g, ms in groups.items():
        if len(ms) < k:
            raise SettingsError(f"side {g} has {len(ms)} muscles, fewer than the {k} synergies")
    if restarts < 1:
        raise SettingsError(f"restarts must be >= 1, got {restarts}")
    n, c = len(data.time), len(data.coordinates)
    basis = bspline_basis(n, n_nodes)
    allowable = np.broadcast_to(np.atleast_1d(np.asarray(costs.moment_allowable_error, float)),
                                (c,))
    zeros = np.zeros((n, len(data.muscles)))
    passive = muscle_tendon_force(zeros, data.muscle_tendon_lengths,
                                  data.muscle_tendon_velocities, data.parameters, pennation)
    active = muscle_tendon_force(zeros + 1, data.muscle_tendon_lengths,
                                 data.muscle_tendon_velocities, data.parameters,
                                 pennation) - passive
    tracked = set(data.tracked_muscles)
    n_tracked, n_untracked = len(data.tracked_muscles), len(data.untracked_muscles)

    symbols, parts, node_symbols, moment, tracking, effort = [], {}, {}, 0, 0, 0
    for g, muscles in groups.items():
        cols = [data.muscles.index(m) for m in muscles]
        W, B = ca.MX.sym(f"W_{g}", k, len(muscles)), ca.MX.sym(f"B_{g}", n_nodes, k)
        symbols += [ca.vec(W), ca.vec(B)]
        A = ca.mtimes(ca.mtimes(ca.DM(basis), B), W)                       # (n, m_g)
        force = ca.DM(active[:, cols]) * A + ca.DM(passive[:, cols])
        side_moment = ca.horzcat(*[ca.sum2(force * ca.DM(data.moment_arms[:, cols, j]))
                                   for j in range(c)])
        moment = moment + side_moment
        with_data = [j for j, m in enumerate(muscles) if m in tracked]
        without = [j for j, m in enumerate(muscles) if m not in tracked]
        if with_data:
            target = data.activations[[muscles[j] for j in with_data]].to_numpy(float)
            tracking = tracking + ca.sumsqr(A[:, with_data] - ca.DM(target))
        if without:
            effort = effort + ca.sumsqr(A[:, without])
        parts[g] = (W, cols)
        node_symbols[g] = B
    terms = {}
    if costs.moment_tracking:
        terms["moment_tracking"] = ca.sumsqr(
            (moment - ca.DM(data.inverse_dynamics_moments)) / ca.repmat(ca.DM(allowable).T,
                                                                        n, 1)) / (n * c)
    if costs.activation_tracking and n_tracked:
        terms["activation_tracking"] = tracking / (
            n * n_tracked * costs.activation_allowable_error ** 2)
    if costs.activation_minimization and n_untracked:
        terms["activation_minimization"] = effort / (
            n * n_untracked * costs.minimization_allowable_value ** 2)
    x = ca.vertcat(*symbols)
    total = sum(terms.values())
    g_expr = ca.vertcat(*[ca.sum2(W) - 1 for W, _ in parts.values()])
    n_equal = g_expr.numel()
    if max_activation is not None:
        if not (np.isfinite(max_activation) and max_activation > 0):
            raise SettingsError(f"max_activation must be positive, got {max_activation}")
        node_activations = [ca.vec(ca.mtimes(node_symbols[g], parts[g][0])) for g in groups]
        g_expr = ca.vertcat(g_expr, *node_activations)
    lbg = np.r_[np.zeros(n_equal), np.full(g_expr.numel() - n_equal, -np.inf)]
    ubg = np.r_[np.zeros(n_equal), np.full(g_expr.numel() - n_equal,
                                           np.inf if max_activation is None
                                           else float(max_activation))]
    solver = ipopt.nlp_solver("trunk_synergies", {"x": x, "f": total, "g": g_expr},
                              max_iterations=max_iterations, tolerance=tolerance)
    evaluate = ca.Function("trunk_terms", [x], [moment, *terms.values()])
    lbx, ubx = np.zeros(x.numel()), np.full(x.numel(), np.inf)
    offset = 0
    for g, muscles in groups.items():
        ubx[offset:offset + k * len(muscles)] = 1.0
        offset += k * len(muscles) + n_nodes * k

    def pack(start):
        return np.concatenate([np.r_[W.ravel(order="F"), B.ravel(order="F")]
                               for W, B in (start[g] for g in groups)])

    def unpack(vector):
        out, offset = {}, 0
        for g, muscles in groups.items():
            size = k * len(muscles)
            W = vector[offset:offset + size].reshape((k, len(muscles)), order="F")
            B = vector[offset + size:offset + size + n_nodes * k].reshape((n_nodes, k),
                                                                          order="F")
            out[g] = (W, B)
            offset += size + n_nodes * k
        return out

    rng = np.random.default_rng(seed)
    starts = [pack(_start(data, groups, k, basis, rng, r == 0, nmf_restarts, seed))
              for r in range(restarts)]
    t0 = _time.perf_counter()
    best, history = None, []
    for r, x0 in enumerate(starts):
        sol = ipopt.solve(solver, x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        history.append({"start": r, "status": sol.status, "cost": sol.objective,
                        "iterations": sol.iterations, "seconds": sol.seconds})
        if sol.status in CONVERGED and (best is None or sol.objective < best.objective):
            best = sol
    seconds = _time.perf_counter() - t0
    if best is None:
        raise SolverError("trunk synergies: IPOPT did not converge from any start ("
                          + "; ".join(f"start {h['start']}: {h['status']}" for h in history)
                          + ")")
    xbest = np.maximum(best.x, 0.0)
    values = [np.asarray(v, float) for v in evaluate(xbest)]
    model = values[0]
    term_values = {name: float(v.ravel()[0]) for name, v in zip(terms, values[1:])}
    synergies = _ncp_result(data, groups, unpack(xbest), basis, model, term_values,
                            history, seconds, costs, pennation)
    return _fit(data, groups, synergies, model, seconds,
                dict(n_synergies=k, restarts=int(restarts), seed=int(seed),
                     max_activation=None if max_activation is None else float(max_activation),
                     converged_starts=sum(h["status"] in CONVERGED for h in history),
                     cost=float(best.objective), cost_terms=term_values,
                     groups=groups), active, passive)


def _ncp_result(data, groups, solution, basis, model, terms, history, seconds, costs,
                pennation) -> NCPResult:
    """The solution as an :class:`nmsm.ncp.NCPResult` (synergies ordered by time of peak)."""
    index = pd.Index(data.time, name="time")
    activations = pd.DataFrame(0.0, index=index, columns=data.muscles)
    labels, rows, columns, nodes = [], [], {}, {}
    for g, muscles in groups.items():
        W, B = solution[g]
        S = basis @ B
        order = np.argsort(np.argmax(S, axis=0), kind="stable")
        W, B, S = W[order], B[:, order], S[:, order]
        nodes[g] = B
        activations[muscles] = S @ W
        for p in range(W.shape[0]):
            labels.append(f"{g}_{p + 1}")
            row = pd.Series(0.0, index=data.muscles)
            row[muscles] = W[p]
            rows.append(row)
            columns[labels[-1]] = S[:, p]
    names = [f"{c}_moment" for c in data.coordinates]
    tracked = data.activations.copy()
    tracked.index = index
    rmse = {c: float(np.sqrt(np.mean((model[:, j] - data.inverse_dynamics_moments[:, j]) ** 2)))
            for j, c in enumerate(data.coordinates)}
    metrics = {
        "n_synergies": len(rows) // len(groups), "n_nodes": basis.shape[1],
        "vaf": (variance_accounted_for(tracked.to_numpy(), activations[tracked.columns]
                                       .to_numpy()) if len(tracked.columns) else None),
        "moment_rmse": rmse,
        "activation_rmse": {m: float(np.sqrt(np.mean((activations[m] - tracked[m]) ** 2)))
                            for m in tracked.columns},
        "cost": float(sum(terms.values())), "cost_terms": terms, "starts": history,
        "seconds": seconds, "tracked_muscles": list(tracked.columns),
        "untracked_muscles": data.untracked_muscles, "pennation": pennation,
        "symmetric": False, "costs": dict(costs.__dict__), "source": data.source,
        "spline": "bspline"}
    return NCPResult(pd.DataFrame(rows, index=pd.Index(labels, name="synergy")),
                     pd.DataFrame(columns, index=index), activations,
                     pd.DataFrame(model, index=index, columns=names),
                     pd.DataFrame(data.inverse_dynamics_moments, index=index, columns=names),
                     tracked, groups, nodes, metrics)


def _fit(data, groups, synergies, model, seconds, info, active, passive):
    """Per-joint RMSE and R², per-side VAF of the tracked activations, lower-back summary,
    and the RMSE of the starting activations (tracked as they are, the rest 0)."""
    measured = data.inverse_dynamics_moments
    rmse = dict(synergies.metrics["moment_rmse"])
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
    start = np.zeros_like(active)
    for j, m in enumerate(data.muscles):
        if m in tracked:
            start[:, j] = data.activations[m].to_numpy(float)
    before = np.einsum("nm,nmc->nc", active * start + passive, data.moment_arms)
    initial_rmse = {c: float(np.sqrt(np.mean((before[:, j] - measured[:, j]) ** 2)))
                    for j, c in enumerate(data.coordinates)}
    return TrunkSynergyResult(synergies, rmse, r_squared, vaf, lower_back, initial_rmse,
                              seconds, info)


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
    from .contralateral import sample_cycle_geometry, transfer_parameters
    from .trunk_muscles import sample_model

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
    lengths, arms, measured = sample_cycle_geometry(model_path, parameters.names,
                                                    coordinates, time, joint_moments)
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
                           model_path=None, max_activation: float | None = None,
                           joint_moments=None) -> tuple:
    """The sample subject's estimate: :func:`nmsm.contralateral.sample_left_leg` (or
    ``chain`` = ``(LeftLegEstimate, MTPResult, right-leg model parameters)`` from an
    earlier run), :func:`trunk_data`, then :func:`estimate_trunk_synergies` with
    :data:`SAMPLE_COSTS` updated by ``costs``. The left leg's moment RMSEs of the first
    task are kept in ``info["left_leg_rmse_before"]``. ``max_activation``: see
    :func:`estimate_trunk_synergies`; ``joint_moments``: the moments to track (default
    ``IDData/gait_1.sto``), see :func:`trunk_data`.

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
    data = trunk_data(mtp_result, right_parameters, left_estimate, model_path, joint_moments)
    result = estimate_trunk_synergies(data, n_synergies, {**SAMPLE_COSTS, **(costs or {})},
                                      restarts=restarts, seed=seed,
                                      max_activation=max_activation)
    result.info["left_leg_rmse_before"] = dict(left_estimate.rmse)
    result.info["left_leg_r_squared_before"] = dict(left_estimate.r_squared)
    return result, left_estimate, mtp_result
