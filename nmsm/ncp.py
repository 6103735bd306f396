"""Neural control personalization (NCP): muscle synergies that reproduce joint moments.

Two steps, as in the NMSM Pipeline's neural control personalization (dissertation,
Appendix C, "Synergy Optimization"):

1. **Non-negative matrix factorization** (:func:`nmsm.synergies.nmf`, :func:`vaf_curve`) of
   a table of muscle activations ``A`` (frames x muscles) into time-varying synergy activations ``S``
   (frames x synergies) and time-invariant synergy vectors ``W`` (synergies x muscles),
   ``A ~ S W``, both non-negative, each synergy vector summing to 1. The quality of the
   factorization is the variance accounted for,

       VAF = 1 - sum((A - S W)^2) / sum(A^2)

   with the *uncentered* total sum of squares (the usual definition in the synergy
   literature; the dissertation uses "VAF > 95 %" to choose the number of synergies
   without writing the formula). :func:`choose_synergy_count` picks the smallest count
   whose VAF exceeds a threshold.

2. **Synergy optimization** (:func:`optimize_synergies`): the activations of each side are
   ``a_i(t) = sum_p w_ip s_p(t)`` with ``w_ip >= 0``, ``sum_i w_ip = 1`` and ``s_p(t)`` a
   cubic B-spline with non-negative nodes (default 21 over the cycle, so ``s_p >= 0``
   everywhere). The cost, averaged over the frames, is

       1/n_coord sum_j ((M_jk - M_jk^ID) / M*)^2
     + 1/n_tracked sum_i ((a_ik - a_ik^data) / a*)^2
     + 1/n_untracked sum_i (a_ik / a_min*)^2

   where the model moments ``M = sum_i r_ij F_i(a_i)`` come from the muscle model of
   :mod:`nmsm.muscle` with muscle-tendon lengths, velocities and moment arms over the
   cycle. It is solved with CasADi/IPOPT and exact derivatives, from the NMF solution and
   from random starts. With two sides the weights can be forced bilaterally symmetric.

Entry points: :func:`nmsm.ncp_data.load_ncp_data` (inputs from files: activations, inverse
dynamics, MuscleAnalysis output or a :mod:`nmsm.surrogate` surrogate, calibrated parameters
from an ``.osimx`` or an nmsm MTP result), :func:`nmsm.ncp_data.data_from_mtp` (inputs from an
in-memory :class:`nmsm.mtp.MTPResult`), :func:`nmsm.samples.sample_chain` (the sample subject:
nmsm's MTP, then its output as NCP inputs), :func:`nmsm.samples.sample_data` (the sample
subject with the reference pipeline's inputs), :func:`personalize` (VAF curve + synergy
optimization), :func:`run_settings` (``nmsm ncp``). NMF, VAF and synergy matching are in
:mod:`nmsm.synergies` (their names stay importable from here).
Results are :class:`NCPResult` (``save``/``load``: ``.sto`` files + ``result.json``).

Units: moments N m, forces N, lengths m, velocities m/s, activations 0-1, time s.
"""
from __future__ import annotations

import json
import time as _time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from . import ipopt, results, splines
from .errors import DataError, SettingsError, SolverError
from .ncp_data import (NCPData, data_from_mtp, default_groups, load_ncp_data,
                       read_mtp_parameters, surrogate_geometry)
from .reference_files import read_osimx_parameters
from .runtime import progress
from .synergies import (NEGATIVE_ACTIVATION_TOLERANCE, NMFResult, check_activations,
                        choose_synergy_count, match_synergies, nmf, vaf_curve,
                        variance_accounted_for)

__all__ = [
    "NMFResult", "NEGATIVE_ACTIVATION_TOLERANCE", "check_activations", "nmf", "vaf_curve",
    "choose_synergy_count", "match_synergies", "variance_accounted_for", "NCPData",
    "default_groups", "load_ncp_data", "data_from_mtp", "surrogate_geometry",
    "read_mtp_parameters", "read_osimx_parameters", "bspline_basis", "interpolating_basis",
    "SPLINES", "fit_nodes", "CostTerms", "model_moments", "NCPResult", "optimize_synergies",
    "personalize", "SETTINGS_TEMPLATE", "run_settings",
]

# the sample set-ups moved to nmsm.samples; their old names here resolve lazily (PEP 562)
_SAMPLE_NAMES = ("sample_data", "sample_mtp", "sample_chain")


def __getattr__(name):
    if name in _SAMPLE_NAMES:
        from . import samples

        return getattr(samples, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ----------------------------------------------------------------------------------------
# B-spline synergy activations
# ----------------------------------------------------------------------------------------


def bspline_basis(n_frames: int, n_nodes: int = 21, degree: int = 3) -> np.ndarray:
    """Clamped uniform B-spline basis over the cycle: ``(n_frames, n_nodes)``.

    ``s(t_k) = basis[k] @ nodes``; the basis functions are non-negative and sum to 1 at
    every frame, so non-negative nodes give a non-negative synergy activation bounded by
    the largest node.
    """
    n_frames, n_nodes, degree = int(n_frames), int(n_nodes), int(degree)
    if n_nodes < degree + 1:
        raise SettingsError(f"B-spline: {n_nodes} nodes are too few for degree {degree} "
                            f"(need at least {degree + 1})")
    if n_frames < 2:
        raise DataError(f"B-spline: need at least 2 frames, got {n_frames}")
    interior = np.linspace(0.0, 1.0, n_nodes - degree + 1)
    knots = np.concatenate([np.zeros(degree), interior, np.ones(degree)])
    t = np.linspace(0.0, 1.0, n_frames)
    return splines.bspline_basis(t, knots, degree)


def interpolating_basis(n_frames: int, n_nodes: int = 21) -> np.ndarray:
    """Cubic interpolating spline (not-a-knot) through ``n_nodes`` equally spaced node
    values over the cycle: ``(n_frames, n_nodes)``, ``s(t_k) = basis[k] @ nodes``.

    This is the reference pipeline's parametrization: non-negative node values do *not*
    keep the curve non-negative between the nodes.
    """
    from scipy.interpolate import CubicSpline

    n_frames, n_nodes = int(n_frames), int(n_nodes)
    if n_nodes < 4:
        raise SettingsError(f"interpolating spline: need at least 4 nodes, got {n_nodes}")
    nodes_t = np.linspace(0.0, 1.0, n_nodes)
    return CubicSpline(nodes_t, np.eye(n_nodes), axis=0, bc_type="not-a-knot")(
        np.linspace(0.0, 1.0, n_frames))


SPLINES = {"bspline": bspline_basis, "interpolating": interpolating_basis}


def fit_nodes(basis, curves) -> np.ndarray:
    """Non-negative B-spline nodes (n_nodes, n_curves) that best fit ``curves`` (frames x n)."""
    from scipy.optimize import nnls

    curves = np.asarray(curves, float)
    return np.column_stack([nnls(basis, curves[:, p])[0] for p in range(curves.shape[1])])


def _bilateral_pairs(groups: dict) -> tuple:
    """(right group, left group, index into left muscles for each right muscle)."""
    if set(groups) != {"RightLeg", "LeftLeg"} and len(groups) != 2:
        raise SettingsError("bilateral symmetry needs exactly two synergy groups (one per side), "
                            f"got {', '.join(groups)}")
    right, left = ("RightLeg", "LeftLeg") if "RightLeg" in groups else tuple(groups)
    base_left = {m[:-2] if m[-2:] in ("_r", "_l") else m: i for i, m in enumerate(groups[left])}
    index = []
    for m in groups[right]:
        base = m[:-2] if m[-2:] in ("_r", "_l") else m
        if base not in base_left:
            raise SettingsError(f"bilateral symmetry: muscle '{m}' of group {right} has no "
                                f"counterpart in group {left}")
        index.append(base_left[base])
    if len(index) != len(groups[left]):
        raise SettingsError(f"bilateral symmetry: groups {right} and {left} have different "
                            "muscles")
    return right, left, np.array(index)


# ----------------------------------------------------------------------------------------
# Synergy optimization
# ----------------------------------------------------------------------------------------


@dataclass
class CostTerms:
    """Cost terms of the synergy optimization, each normalized by an allowable error.

    ``moment_allowable_error`` N m (one value, or one per coordinate);
    ``activation_allowable_error`` and
    ``minimization_allowable_value`` in activation units (0-1). A disabled term is left
    out; the activation minimization acts on the muscles without data only.

    ``moment_rmse_limit`` (N m; one value, one per coordinate, or None): a constraint, not
    a cost - the joint-moment RMSE over the cycle of each coordinate must not exceed it.
    With ``moment_tracking=False`` the problem becomes "the synergy activations closest to
    the activation data (largest VAF when every muscle has data) whose moments are within
    the limits" (the epsilon-constraint form of the trade-off the weighted terms make).
    """

    moment_tracking: bool = True
    moment_allowable_error: float | list = 10.0
    activation_tracking: bool = True
    activation_allowable_error: float = 0.05
    activation_minimization: bool = True
    minimization_allowable_value: float = 0.05
    moment_rmse_limit: float | list | None = None

    def __post_init__(self):
        limit = self.moment_rmse_limit
        if limit is not None and np.size(limit) == 0:
            self.moment_rmse_limit = None  # an empty list in a settings file: no limit
        elif limit is not None:
            value = np.atleast_1d(np.asarray(limit, float))
            if value.ndim != 1 or not np.all(np.isfinite(value)) or not np.all(value > 0):
                raise SettingsError(f"NCP cost: moment_rmse_limit must be positive N m, got {limit}")
            self.moment_rmse_limit = (value.tolist() if value.size > 1 else float(value[0]))
        for key in ("moment_allowable_error", "activation_allowable_error",
                    "minimization_allowable_value"):
            value = np.atleast_1d(np.asarray(getattr(self, key), float))
            if value.ndim != 1 or value.size == 0 or not np.all(value > 0):
                raise SettingsError(f"NCP cost: {key} must be positive, got {getattr(self, key)}")
        if not (self.moment_tracking or self.activation_tracking):
            raise SettingsError("NCP cost: enable moment tracking or activation tracking "
                                "(activation minimization alone has the trivial solution 0)")


class _Layout:
    """Design variables of the synergy optimization and their meaning.

    x = [weights of each independent group (synergies x muscles, column-major) ...,
         nodes of each group (nodes x synergies, column-major) ...].
    """

    def __init__(self, groups: dict, n_synergies: int, n_nodes: int, symmetric: bool):
        self.groups = {g: list(m) for g, m in groups.items()}
        self.k = int(n_synergies)
        self.n_nodes = int(n_nodes)
        self.mirror = None  # (right, left, inverse index) when the left weights mirror the right
        if symmetric:
            right, left, index = _bilateral_pairs(self.groups)
            self.mirror = (right, left, np.argsort(index))
        self.weight_slices, self.node_slices = {}, {}
        start = 0
        for g, muscles in self.groups.items():
            if self.mirror and g == self.mirror[1]:
                continue
            self.weight_slices[g] = slice(start, start + self.k * len(muscles))
            start += self.k * len(muscles)
        for g in self.groups:
            self.node_slices[g] = slice(start, start + self.n_nodes * self.k)
            start += self.n_nodes * self.k
        self.size = start

    def weights(self, x, g, reshape):
        if self.mirror and g == self.mirror[1]:
            right = self.weights(x, self.mirror[0], reshape)
            return right[:, self.mirror[2].tolist()] if not isinstance(right, np.ndarray) \
                else right[:, self.mirror[2]]
        return reshape(x[self.weight_slices[g]], self.k, len(self.groups[g]))

    def nodes(self, x, g, reshape):
        return reshape(x[self.node_slices[g]], self.n_nodes, self.k)

    def pack(self, weights: dict, nodes: dict) -> np.ndarray:
        x = np.zeros(self.size)
        for g, sl in self.weight_slices.items():
            x[sl] = np.asarray(weights[g], float).ravel(order="F")
        for g, sl in self.node_slices.items():
            x[sl] = np.asarray(nodes[g], float).ravel(order="F")
        return x


def _np_reshape(v, rows, cols):
    return np.asarray(v, float).reshape((rows, cols), order="F")


def _ca_reshape(v, rows, cols):
    import casadi as ca

    return ca.reshape(v, rows, cols)


def _activations(x, layout: _Layout, basis, muscles, reshape, concat_columns, matmul=np.matmul):
    """Activation table (frames x muscles, model order) from the design variables."""
    columns = {}
    for g, group_muscles in layout.groups.items():
        S = matmul(basis, layout.nodes(x, g, reshape))
        A = matmul(S, layout.weights(x, g, reshape))
        for j, m in enumerate(group_muscles):
            columns[m] = A[:, j]
    return concat_columns([columns[m] for m in muscles])


def _cost_expression(A, data: NCPData, costs: CostTerms, forces, moments, ops):
    """(total, {term: value}) of the cost for activation table ``A`` (numpy or CasADi)."""
    tracked = [data.muscles.index(m) for m in data.tracked_muscles]
    untracked = [data.muscles.index(m) for m in data.untracked_muscles]
    terms = {}
    if costs.moment_tracking:
        M = moments(forces(A))
        allowable = np.atleast_1d(np.asarray(costs.moment_allowable_error, float))
        if allowable.size not in (1, len(data.coordinates)):
            raise SettingsError(f"NCP cost: {allowable.size} moment allowable errors for "
                                f"{len(data.coordinates)} coordinates")
        scale = np.broadcast_to(1.0 / allowable, data.inverse_dynamics_moments.shape)
        err = (M - data.inverse_dynamics_moments) * scale
        terms["moment_tracking"] = ops["mean"](err**2)
    if costs.activation_tracking and tracked:
        target = data.activations[data.tracked_muscles].to_numpy(float)
        err = (ops["columns"](A, tracked) - target) / costs.activation_allowable_error
        terms["activation_tracking"] = ops["mean"](err**2)
    if costs.activation_minimization and untracked:
        err = ops["columns"](A, untracked) / costs.minimization_allowable_value
        terms["activation_minimization"] = ops["mean"](err**2)
    total = 0
    for value in terms.values():
        total = total + value
    return total, terms


def _moment_rmse_limits(costs: CostTerms, data: NCPData):
    """Per-coordinate moment RMSE limits (N m) of ``costs``, or None."""
    if costs.moment_rmse_limit is None:
        return None
    limits = np.atleast_1d(np.asarray(costs.moment_rmse_limit, float))
    if limits.size not in (1, len(data.coordinates)):
        raise SettingsError(f"NCP cost: {limits.size} moment RMSE limits for "
                            f"{len(data.coordinates)} coordinates ({', '.join(data.coordinates)})")
    return np.broadcast_to(limits, (len(data.coordinates),)).astype(float)


def _numpy_ops():
    return {"mean": lambda e: float(np.mean(e)), "columns": lambda A, idx: A[:, idx]}


def _casadi_ops():
    import casadi as ca

    def mean(e):
        return ca.sum1(ca.sum2(e)) / (e.shape[0] * e.shape[1])

    return {"mean": mean, "columns": lambda A, idx: A[:, idx]}


def _forces_numpy(data, pennation):
    from .muscle import muscle_tendon_force

    return lambda A: muscle_tendon_force(A, data.muscle_tendon_lengths,
                                         data.muscle_tendon_velocities, data.parameters,
                                         pennation=pennation)


def _moments_numpy(data):
    from .muscle import muscle_moments

    return lambda F: muscle_moments(F, data.moment_arms)


def model_moments(activations, data: NCPData, pennation="constant_angle") -> np.ndarray:
    """Joint moments (frames x coordinates, N m) of an activation table through the muscle
    model of :mod:`nmsm.muscle` and the moment arms of ``data``."""
    A = np.asarray(activations, float)
    return _moments_numpy(data)(_forces_numpy(data, pennation)(A))


def group_starts(data: NCPData, groups: dict, k: int, basis, rng, from_nmf: bool,
                 nmf_restarts: int, seed: int) -> dict:
    """Start of a synergy optimization, per group: {group: (weights (k, m), spline nodes
    (n_nodes, k))} - from the NMF of the group's tracked activations (untracked muscles at
    a small weight, rows summing to 1), or random (``rng``) when ``from_nmf`` is false or
    the group tracks fewer than ``k`` muscles. ``basis``: (frames, n_nodes)."""
    tracked = set(data.tracked_muscles)
    mean_activation = float(np.mean(data.activations.to_numpy())) if tracked else 0.05
    out = {}
    for g, muscles in groups.items():
        m = len(muscles)
        cols = [j for j, name in enumerate(muscles) if name in tracked]
        if from_nmf and len(cols) >= k:
            fit = nmf(data.activations[[muscles[j] for j in cols]].to_numpy(), k,
                      restarts=nmf_restarts, seed=seed)
            W = np.full((k, m), 0.02 / max(m, 1))
            W[:, cols] = fit.weights
            S = fit.synergy_activations * W.sum(axis=1)[None, :]
            W = W / W.sum(axis=1, keepdims=True)
            B = fit_nodes(basis, S)
        else:
            W = rng.uniform(0.05, 1.0, (k, m))
            W /= W.sum(axis=1, keepdims=True)
            B = rng.uniform(0.0, 2.0 * mean_activation * m / k, (basis.shape[1], k))
        out[g] = (W, np.maximum(B, 1e-6))
    return out


def _initial_guess(data: NCPData, layout: _Layout, basis, rng, from_nmf: bool,
                   nmf_restarts: int, seed: int):
    starts = group_starts(data, layout.groups, layout.k, basis, rng, from_nmf, nmf_restarts,
                          seed)
    weights = {g: W for g, (W, _) in starts.items()}
    nodes = {g: B for g, (_, B) in starts.items()}
    if layout.mirror:  # start the shared weights from the mean of both sides' NMF
        right, left, inverse = layout.mirror
        index = np.argsort(inverse)  # left column of each right muscle
        order, _ = match_synergies(weights[right], weights[left][:, index])
        weights[right] = 0.5 * (weights[right] + weights[left][order][:, index])
        nodes[left] = nodes[left][:, order]
    return layout.pack(weights, nodes)

@dataclass
class NCPResult:
    """Result of neural control personalization (see :func:`optimize_synergies`).

    ``synergy_weights``: rows = synergies (labelled ``<group>_<p>``), columns = muscles,
    non-negative, each row sums to 1 over its group's muscles (0 elsewhere).
    ``synergy_activations``: frames x synergies; ``activations``: reconstructed muscle
    activations (frames x muscles); ``model_moments`` and ``inverse_dynamics_moments``:
    frames x coordinates (N m); ``tracked_activations``: the activation data;
    ``metrics``: VAF, RMSEs, cost terms, solver statistics.
    """

    synergy_weights: pd.DataFrame
    synergy_activations: pd.DataFrame
    activations: pd.DataFrame
    model_moments: pd.DataFrame
    inverse_dynamics_moments: pd.DataFrame
    tracked_activations: pd.DataFrame
    groups: dict
    nodes: dict
    metrics: dict
    settings: dict = field(default_factory=dict)

    @property
    def n_synergies(self) -> int:
        return int(self.metrics["n_synergies"])

    @property
    def vaf(self) -> float:
        return float(self.metrics["vaf"])

    @property
    def moment_rmse(self) -> dict:
        return dict(self.metrics["moment_rmse"])

    def weights_of(self, group: str) -> pd.DataFrame:
        """Synergy vectors of one group: synergies x the group's muscles."""
        rows = [r for r in self.synergy_weights.index if r.rsplit("_", 1)[0] == group]
        return self.synergy_weights.loc[rows, self.groups[group]]

    FILES = {
        "synergy_weights": "synergyWeights.sto",
        "synergy_activations": "synergyActivations.sto",
        "activations": "activations.sto",
        "model_moments": "modelMoments.sto",
        "inverse_dynamics_moments": "inverseDynamicsMoments.sto",
        "tracked_activations": "trackedActivations.sto",
    }

    def save(self, folder) -> Path:
        """Write the .sto files, then ``result.json`` (phase ``ncp``), into ``folder``."""
        from .io import write_storage

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        weights = self.synergy_weights.copy()
        weights.index = pd.Index(np.arange(1, len(weights) + 1, dtype=float), name="time")
        write_storage(folder / self.FILES["synergy_weights"], weights)
        for key in ("synergy_activations", "activations", "model_moments",
                    "inverse_dynamics_moments", "tracked_activations"):
            write_storage(folder / self.FILES[key], getattr(self, key))
        return results.write_metadata(folder, "ncp", {
            "synergy_labels": list(self.synergy_weights.index),
            "groups": self.groups,
            "nodes": {g: np.asarray(v).tolist() for g, v in self.nodes.items()},
            "metrics": self.metrics,
            "settings": self.settings,
            "files": self.FILES,
        })

    @classmethod
    def load(cls, folder) -> "NCPResult":
        """Read a result written by :meth:`save` (or a folder with the older
        ``personalization.json``); DataError naming a missing, foreign or corrupt folder."""
        meta = results.read_metadata(folder, "ncp", "NCP result")
        tables = {key: results.read_table(folder, name, "NCP result")
                  for key, name in cls.FILES.items()}
        weights = tables["synergy_weights"]
        weights.index = pd.Index(meta["synergy_labels"], name="synergy")
        tables["synergy_weights"] = weights
        return cls(groups=meta["groups"],
                   nodes={g: np.asarray(v) for g, v in meta["nodes"].items()},
                   metrics=meta["metrics"], settings=meta.get("settings", {}), **tables)


def optimize_synergies(data: NCPData, n_synergies: int = 3, n_nodes: int = 21,
                       costs: CostTerms | None = None, groups: dict | None = None,
                       symmetric: bool = False, restarts: int = 3, seed: int = 0,
                       max_iterations: int = 1000, tolerance: float = 1e-8,
                       pennation: str = "constant_angle", nmf_restarts: int = 10,
                       spline: str = "bspline",
                       results_dir=None, checkpoint=None, logger=None,
                       show_progress: bool = False) -> NCPResult:
    """Synergy optimization (dissertation Appendix C) with CasADi/IPOPT, exact derivatives.

    Activations of each group (default: one per body side, :func:`default_groups`) are
    ``basis @ nodes @ weights`` with ``n_synergies`` synergies and a cubic B-spline of
    ``n_nodes`` non-negative nodes (``spline="bspline"``, activations >= 0 everywhere; or
    ``"interpolating"``, the reference pipeline's spline through non-negative node values,
    which may dip below 0 between nodes). Start 0 begins at the NMF of the activation data, the others at
    random points (seeded); the best converged solution is kept. ``checkpoint`` (a
    :class:`nmsm.runtime.Checkpoint`) stores the best iterate after every start so a run
    can resume. ``symmetric`` forces the left weights to equal the right ones.
    """
    import casadi as ca

    from .muscle import muscle_moments, muscle_tendon_force

    costs = costs or CostTerms()
    groups = dict(groups or default_groups(data.muscles))
    listed = [m for ms in groups.values() for m in ms]
    missing = [m for m in data.muscles if m not in listed]
    unknown = [m for m in listed if m not in data.muscles]
    if unknown:
        raise SettingsError(f"synergy groups name unknown muscle(s): {', '.join(unknown)}")
    if missing or len(listed) != len(set(listed)):
        raise SettingsError("every muscle must belong to exactly one synergy group; "
                            f"missing: {', '.join(missing) or '-'}")
    for g, ms in groups.items():
        if len(ms) < n_synergies:
            raise SettingsError(f"synergy group {g} has {len(ms)} muscles, fewer than the "
                                f"{n_synergies} synergies")
    if restarts < 1:
        raise SettingsError(f"restarts must be >= 1, got {restarts}")
    layout = _Layout(groups, n_synergies, n_nodes, symmetric)
    if spline not in SPLINES:
        raise SettingsError(f"unknown synergy spline '{spline}' (use {' or '.join(SPLINES)})")
    basis = SPLINES[spline](len(data.time), n_nodes)
    n = len(data.time)

    x = ca.SX.sym("x", layout.size)
    A_sym = _activations(x, layout, ca.DM(basis), data.muscles, _ca_reshape,
                         lambda cols: ca.horzcat(*cols),
                         ca.mtimes)
    forces = lambda A: muscle_tendon_force(A, data.muscle_tendon_lengths,  # noqa: E731
                                           data.muscle_tendon_velocities, data.parameters,
                                           pennation=pennation)
    moments = lambda F: muscle_moments(F, data.moment_arms)  # noqa: E731
    total, _ = _cost_expression(A_sym, data, costs, forces, moments, _casadi_ops())
    constraints = []
    for g in layout.weight_slices:
        W = layout.weights(x, g, _ca_reshape)
        constraints.append(ca.sum2(W) - 1.0)
    n_equal = sum(c.numel() for c in constraints)
    limits = _moment_rmse_limits(costs, data)
    if limits is not None:  # mean squared moment error / limit^2 <= 1 per coordinate
        error = moments(forces(A_sym)) - data.inverse_dynamics_moments
        for j, limit in enumerate(limits):
            constraints.append(ca.sum1(error[:, j] ** 2) / (n * limit ** 2))
    g_expr = ca.vertcat(*constraints)
    lbg = np.concatenate([np.zeros(n_equal), np.full(g_expr.numel() - n_equal, -np.inf)])
    ubg = np.concatenate([np.zeros(n_equal), np.ones(g_expr.numel() - n_equal)])
    solver = ipopt.nlp_solver("ncp", {"x": x, "f": total, "g": g_expr},
                              max_iterations=max_iterations, tolerance=tolerance)
    lbx = np.zeros(layout.size)
    ubx = np.full(layout.size, np.inf)
    for sl in layout.weight_slices.values():
        ubx[sl] = 1.0

    signature = {"muscles": data.muscles, "n_synergies": int(n_synergies),
                 "n_nodes": int(n_nodes), "groups": layout.groups, "symmetric": bool(symmetric),
                 "spline": spline,
                 "costs": costs.__dict__, "restarts": int(restarts), "seed": int(seed)}
    best_x, best_cost, done, history = None, np.inf, 0, []
    if checkpoint is not None:
        saved = checkpoint.load()
        if saved is not None and saved[1].get("signature") == json.loads(json.dumps(signature)):
            arrays, meta = saved
            done, history = int(meta["completed"]), list(meta["history"])
            if "x" in arrays:
                best_x, best_cost = arrays["x"], float(meta["best_cost"])
            if logger:
                logger.info("resuming NCP from checkpoint after %d of %d starts", done, restarts)

    rng = np.random.default_rng(seed)
    starts = [_initial_guess(data, layout, basis, rng, r == 0, nmf_restarts, seed)
              for r in range(restarts)]
    t0 = _time.perf_counter()
    for r in progress(range(done, restarts), total=restarts, initial=done,
                      desc=f"NCP {n_synergies} synergies", disable=not show_progress or None):
        sol = ipopt.solve(solver, x0=starts[r], lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        status, cost = sol.status, sol.objective
        entry = {"start": r, "status": status, "cost": cost, "iterations": sol.iterations,
                 "seconds": sol.seconds}
        history.append(entry)
        if logger:
            logger.info("start %d: %s, cost %.6g, %d iterations, %.1f s", r, status, cost,
                        entry["iterations"], entry["seconds"])
        if status in ipopt.CONVERGED and cost < best_cost:
            best_x, best_cost = sol.x, cost
        if checkpoint is not None:
            arrays = {} if best_x is None else {"x": best_x}
            checkpoint.save(arrays, {"signature": signature, "completed": r + 1,
                                     "history": history, "best_cost": best_cost})
    if best_x is None:
        hint = ("" if limits is None else " - the moment RMSE limits "
                + ", ".join(f"{c} {v:g} N m" for c, v in zip(data.coordinates, limits))
                + " may be out of reach of this many synergies")
        raise SolverError("NCP: IPOPT did not converge from any start ("
                          + "; ".join(f"start {h['start']}: {h['status']}" for h in history)
                          + ")" + hint)
    best_x = np.maximum(best_x, 0.0)
    result = _make_result(best_x, data, layout, basis, costs, pennation, history,
                          _time.perf_counter() - t0)
    result.metrics["spline"] = spline
    return result


def _make_result(x, data, layout, basis, costs, pennation, history, seconds) -> NCPResult:
    index = pd.Index(data.time, name="time")
    labels, weight_rows, synergy_columns, nodes = [], [], {}, {}
    for g, muscles in layout.groups.items():
        W = layout.weights(x, g, _np_reshape)
        B = layout.nodes(x, g, _np_reshape)
        S = basis @ B
        order = np.argsort(np.argmax(S, axis=0), kind="stable")  # by time of peak
        W, B, S = W[order], B[:, order], S[:, order]
        nodes[g] = B
        for p in range(layout.k):
            label = f"{g}_{p + 1}"
            labels.append(label)
            row = pd.Series(0.0, index=data.muscles)
            row[muscles] = W[p]
            weight_rows.append(row)
            synergy_columns[label] = S[:, p]
    weights = pd.DataFrame(weight_rows, index=pd.Index(labels, name="synergy"))
    A = _activations(x, layout, basis, data.muscles, _np_reshape, np.column_stack)
    activations = pd.DataFrame(A, index=index, columns=data.muscles)
    M = model_moments(A, data, pennation)
    moment_names = [f"{c}_moment" for c in data.coordinates]
    moments = pd.DataFrame(M, index=index, columns=moment_names)
    inverse = pd.DataFrame(data.inverse_dynamics_moments, index=index, columns=moment_names)
    tracked = data.activations.copy()
    tracked.index = index
    total, terms = _cost_expression(A, data, costs, _forces_numpy(data, pennation),
                                    _moments_numpy(data), _numpy_ops())
    rmse = {c: float(np.sqrt(np.mean((M[:, j] - data.inverse_dynamics_moments[:, j]) ** 2)))
            for j, c in enumerate(data.coordinates)}
    metrics = {
        "n_synergies": layout.k, "n_nodes": layout.n_nodes,
        "vaf": (variance_accounted_for(tracked.to_numpy(), activations[tracked.columns].to_numpy())
                if len(tracked.columns) else None),
        "moment_rmse": rmse,
        "activation_rmse": {m: float(np.sqrt(np.mean((activations[m] - tracked[m]) ** 2)))
                            for m in tracked.columns},
        "cost": total, "cost_terms": terms, "starts": history, "seconds": seconds,
        "tracked_muscles": list(tracked.columns), "untracked_muscles": data.untracked_muscles,
        "pennation": pennation, "symmetric": layout.mirror is not None,
        "costs": dict(costs.__dict__), "source": data.source,
    }
    return NCPResult(weights, pd.DataFrame(synergy_columns, index=index), activations, moments,
                     inverse, tracked, layout.groups, nodes, metrics)


# ----------------------------------------------------------------------------------------
# The phase: NMF synergy count + synergy optimization, from settings
# ----------------------------------------------------------------------------------------


def personalize(data: NCPData, n_synergies: int = 0, nmf_counts=range(2, 9),
                nmf_restarts: int = 10, vaf_threshold: float = 0.95, seed: int = 0,
                show_progress: bool = False, logger=None, **options) -> NCPResult:
    """Neural control personalization of ``data``.

    The VAF curve of the NMF of the activation data over ``nmf_counts`` is computed per
    synergy group (muscles with data only); ``n_synergies = 0`` takes the smallest count
    whose VAF exceeds ``vaf_threshold`` in every group. Then :func:`optimize_synergies`
    runs with that count (``options`` are passed on). The VAF curves are stored in
    ``result.metrics['nmf_vaf']`` (group -> {count: VAF}).
    """
    groups = dict(options.pop("groups", None) or default_groups(data.muscles))
    curves, chosen = {}, []
    for g, muscles in groups.items():
        tracked = [m for m in muscles if m in data.activations.columns]
        if len(tracked) < 2:
            continue
        curve = vaf_curve(data.activations[tracked], nmf_counts, restarts=nmf_restarts,
                          seed=seed, show_progress=show_progress)
        curves[g] = {int(c): float(r.vaf) for c, r in curve.items()}
        chosen.append(choose_synergy_count(curve, vaf_threshold))
        if logger:
            logger.info("NMF VAF of %s: %s", g,
                        ", ".join(f"{c}: {100 * v:.2f} %" for c, v in curves[g].items()))
    if not n_synergies:
        if not chosen:
            raise SettingsError("synergy count 0 (automatic) needs activation data of at "
                                "least 2 muscles in a group")
        n_synergies = max(chosen)
        if logger:
            logger.info("chosen: %d synergies (smallest count with VAF > %.1f %%)",
                        n_synergies, 100 * vaf_threshold)
    result = optimize_synergies(data, n_synergies, groups=groups, seed=seed, logger=logger,
                                show_progress=show_progress, nmf_restarts=nmf_restarts,
                                **options)
    result.metrics["nmf_vaf"] = curves
    result.metrics["vaf_threshold"] = vaf_threshold
    return result


SETTINGS_TEMPLATE = """
# nmsm ncp: neural control personalization (muscle synergies)
# Paths are relative to this file. Units: SI (m, N m, s), activations 0-1.

model = ""                  # .osim with the muscles (names, pennation angles, Hill parameters)
muscle_parameters = ""      # calibrated parameters: NMSM Pipeline .osimx or an nmsm MTP results folder ("" = the model's)
activations = ""            # .sto of the activations to track (e.g. the MTP result's activations.sto)
inverse_dynamics = ""       # .sto of inverse-dynamics joint moments (<coordinate>_moment columns); its frames are used
muscle_analysis = ""        # folder with OpenSim MuscleAnalysis files <trial>_Length/_Velocity/_MomentArm_<coordinate>.sto
trial = "gait_1"            # file prefix of the trial in muscle_analysis
surrogate = ""              # instead of muscle_analysis: a muscle-geometry surrogate (surrogate.json of 'nmsm surrogate')
kinematics = ""             # with surrogate: .sto/.mot joint angles of the cycle (e.g. inverse kinematics)
coordinates = ["hip_flexion_r", "knee_angle_r", "ankle_angle_r"]   # joint moments to track
muscles = []                # muscles in the problem ([] = every model muscle in the length file)
untracked_muscles = []      # muscles whose activation data are ignored (their activations are minimized)
results_dir = "ncp_results"
max_contraction_velocity_factor = 10.0   # v_max in optimal fibre lengths per second

synergy_count = 0           # 0 = smallest count with NMF VAF > vaf_threshold
nmf_counts = [2, 3, 4, 5, 6, 7, 8]
nmf_restarts = 10
vaf_threshold = 0.95
nodes = 21                  # B-spline nodes of each synergy activation over the cycle
spline = "bspline"          # bspline (activations >= 0 everywhere) or interpolating (the reference pipeline's; may dip below 0)
enforce_bilateral_symmetry = false       # left synergy weights = right ones (two groups needed)
restarts = 3                # start 0 from the NMF, the others random
seed = 0
max_iterations = 1000       # IPOPT iterations per start
tolerance = 1e-8            # IPOPT tolerance
pennation = "constant_angle"   # muscle model: constant_angle (reference pipeline) or constant_width (OpenSim)

[cost]
moment_tracking = true
moment_allowable_error = 10.0          # N m
activation_tracking = true
activation_allowable_error = 0.05
activation_minimization = true         # muscles without data
minimization_allowable_value = 0.05
moment_rmse_limit = []                 # N m per coordinate, e.g. [4.6, 3.4, 4.9]: a constraint on each moment RMSE ([] = none);
                                       # with moment_tracking = false: the activations closest to the data within these limits

[synergy_groups]
# group name = [muscles]; empty = one group per side (suffix _r -> RightLeg, _l -> LeftLeg, other -> Trunk)
"""


def run_settings(settings: dict, settings_path=None) -> NCPResult:
    """Run NCP from a settings dict (see :data:`SETTINGS_TEMPLATE`); write the results."""
    from .runtime import Checkpoint, phase_logger
    from .settings import resolve_path, with_defaults

    settings = with_defaults(settings, SETTINGS_TEMPLATE, settings_path)
    src = settings.get("_settings_path", "settings")
    results = resolve_path(settings, "results_dir", must_exist=False)
    logger = phase_logger("ncp", results)
    for key in ("synergy_count", "nodes", "restarts", "nmf_restarts", "max_iterations"):
        if int(settings[key]) != settings[key] or settings[key] < 0:
            raise SettingsError(f"{src}: setting '{key}' must be a non-negative integer")
    if settings["nodes"] < 4:
        raise SettingsError(f"{src}: setting 'nodes' must be at least 4 (cubic B-spline)")
    if not 0 < settings["vaf_threshold"] < 1:
        raise SettingsError(f"{src}: setting 'vaf_threshold' must be between 0 and 1")
    params = settings["muscle_parameters"]
    if settings["surrogate"]:
        geometry = {"muscle_analysis": None,
                    "surrogate": resolve_path(settings, "surrogate"),
                    "kinematics": resolve_path(settings, "kinematics")}
    else:
        geometry = {"muscle_analysis": resolve_path(settings, "muscle_analysis")}
    data = load_ncp_data(
        resolve_path(settings, "model"), resolve_path(settings, "activations"),
        resolve_path(settings, "inverse_dynamics"), trial=settings["trial"],
        coordinates=settings["coordinates"],
        muscle_parameters=resolve_path(settings, "muscle_parameters") if params else None,
        muscles=settings["muscles"] or None, untracked_muscles=settings["untracked_muscles"],
        max_contraction_velocity_factor=settings["max_contraction_velocity_factor"],
        **geometry)
    cost = settings["cost"]
    costs = CostTerms(**cost)
    logger.info("NCP: %d muscles (%d with activation data), coordinates %s",
                len(data.muscles), len(data.tracked_muscles), ", ".join(data.coordinates))
    t0 = _time.perf_counter()
    checkpoint = Checkpoint(results, "ncp_checkpoint", logger)
    result = personalize(
        data, n_synergies=int(settings["synergy_count"]), nmf_counts=settings["nmf_counts"],
        nmf_restarts=int(settings["nmf_restarts"]), vaf_threshold=settings["vaf_threshold"],
        seed=int(settings["seed"]), show_progress=True, logger=logger,
        n_nodes=int(settings["nodes"]), costs=costs, groups=settings["synergy_groups"] or None,
        symmetric=settings["enforce_bilateral_symmetry"], restarts=int(settings["restarts"]),
        max_iterations=int(settings["max_iterations"]), tolerance=settings["tolerance"],
        pennation=settings["pennation"], spline=settings["spline"], checkpoint=checkpoint)
    result.settings = {k: v for k, v in settings.items() if not k.startswith("_")}
    result.save(results)
    checkpoint.clear()
    logger.info("NCP done in %.1f s: %d synergies, VAF %.2f %%, moment RMSE %s -> %s",
                _time.perf_counter() - t0, result.n_synergies, 100 * (result.vaf or 0),
                ", ".join(f"{c} {v:.2f} N m" for c, v in result.moment_rmse.items()), results)
    return result
