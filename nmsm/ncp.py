"""Neural control personalization (NCP): muscle synergies that reproduce joint moments.

Two steps, as in the NMSM Pipeline's neural control personalization (dissertation,
Appendix C, "Synergy Optimization"):

1. **Non-negative matrix factorization** (:func:`nmf`, :func:`vaf_curve`) of a table of
   muscle activations ``A`` (frames x muscles) into time-varying synergy activations ``S``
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

Entry points: :func:`load_ncp_data` (inputs from files: activations, inverse dynamics,
MuscleAnalysis output or a :mod:`nmsm.surrogate` surrogate, calibrated parameters from an
``.osimx`` or an nmsm MTP result), :func:`data_from_mtp` (inputs from an in-memory
:class:`nmsm.mtp.MTPResult`), :func:`sample_chain` (the sample subject: nmsm's MTP, then its
output as NCP inputs), :func:`sample_data` (the sample subject with the reference pipeline's
inputs), :func:`personalize` (VAF curve + synergy optimization), :func:`run_settings`
(``nmsm ncp``).
Results are :class:`NCPResult` (``save``/``load``: ``.sto`` files + ``personalization.json``).

Units: moments N m, forces N, lengths m, velocities m/s, activations 0-1, time s.
"""
from __future__ import annotations

import json
import time as _time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.interpolate import BSpline
from scipy.optimize import linear_sum_assignment

from .errors import DataError, ModelError, SettingsError, SolverError
from .io import on_frames, pick_columns, read_table

# ----------------------------------------------------------------------------------------
# Non-negative matrix factorization
# ----------------------------------------------------------------------------------------


def variance_accounted_for(data, reconstruction) -> float:
    """VAF = 1 - SSE / SST with the uncentered total sum of squares SST = sum(data^2)."""
    data = np.asarray(data, float)
    reconstruction = np.asarray(reconstruction, float)
    if data.shape != reconstruction.shape:
        raise DataError(f"VAF: data {data.shape} and reconstruction {reconstruction.shape} "
                        "differ in shape")
    total = float(np.sum(data**2))
    if total == 0.0:
        raise DataError("VAF: the data are all zero")
    return 1.0 - float(np.sum((data - reconstruction) ** 2)) / total


@dataclass
class NMFResult:
    """One factorization ``A ~ synergy_activations @ weights``.

    ``weights``: synergies x muscles, non-negative, each row sums to 1.
    ``synergy_activations``: frames x synergies, non-negative.
    """

    weights: np.ndarray
    synergy_activations: np.ndarray
    vaf: float
    iterations: int

    @property
    def n_synergies(self) -> int:
        return self.weights.shape[0]

    def reconstruction(self) -> np.ndarray:
        return self.synergy_activations @ self.weights


#: Activations down to this value (activation units) count as 0 (rounding, or the residual
#: excitations of either sign of an MTP run); anything more negative is an error.
NEGATIVE_ACTIVATION_TOLERANCE = 0.01


def check_activations(activations, what="activations",
                      tolerance: float = NEGATIVE_ACTIVATION_TOLERANCE) -> np.ndarray:
    """Return ``activations`` as a float array (frames x muscles), values in
    ``[-tolerance, 0)`` set to 0, or raise DataError naming the row and muscle."""
    if isinstance(activations, pd.DataFrame):
        frame = activations
        values = frame.to_numpy(float)
        for j, name in enumerate(frame.columns):
            col = values[:, j]
            if not np.all(np.isfinite(col)):
                row = int(np.flatnonzero(~np.isfinite(col))[0])
                raise DataError(f"{what}: not a finite number", line=row, column=name)
            if np.any(col < -tolerance):
                row = int(np.flatnonzero(col < -tolerance)[0])
                raise DataError(f"{what}: negative activation {col[row]:.4g}", line=row,
                                column=name)
        return np.clip(values, 0.0, None)
    values = np.asarray(activations, float)
    if values.ndim != 2:
        raise DataError(f"{what}: expected a 2-D table (frames x muscles), got shape "
                        f"{values.shape}")
    if not np.all(np.isfinite(values)):
        row, col = np.argwhere(~np.isfinite(values))[0]
        raise DataError(f"{what}: not a finite number", line=int(row), column=int(col))
    if np.any(values < -tolerance):
        row, col = np.argwhere(values < -tolerance)[0]
        raise DataError(f"{what}: negative activation {values[row, col]:.4g}", line=int(row),
                        column=int(col))
    return np.clip(values, 0.0, None)


def _normalize(synergy_activations, weights):
    """Scale so that each synergy vector sums to 1 (the product is unchanged)."""
    sums = weights.sum(axis=1)
    sums = np.where(sums > 0, sums, 1.0)
    return synergy_activations * sums[None, :], weights / sums[:, None]


def _hals(data, synergy_activations, weights, max_iterations, tolerance):
    """Hierarchical alternating least squares for ``data ~ S W`` (S, W >= 0)."""
    floor = 1e-12
    S, W = synergy_activations.copy(), weights.copy()
    total = float(np.sum(data**2))
    previous = np.inf
    k = S.shape[1]
    iteration = 0
    for iteration in range(1, max_iterations + 1):
        WWt = W @ W.T
        AWt = data @ W.T
        for p in range(k):
            if WWt[p, p] > 0:
                S[:, p] = np.maximum(floor, S[:, p] + (AWt[:, p] - S @ WWt[:, p]) / WWt[p, p])
        StS = S.T @ S
        StA = S.T @ data
        for p in range(k):
            if StS[p, p] > 0:
                W[p, :] = np.maximum(floor, W[p, :] + (StA[p, :] - StS[p, :] @ W) / StS[p, p])
        # keep the scale balanced so neither factor drifts towards 0 or infinity
        S, W = _normalize(S, W)
        if iteration % 10 == 0:
            error = float(np.sum((data - S @ W) ** 2)) / total
            # relative or absolute (VAF change below 1e-8 per 10 iterations) stagnation
            if previous - error < max(tolerance * error, 1e-8):
                break
            previous = error
    return S, W, iteration


def nmf(activations, n_synergies: int, restarts: int = 10, max_iterations: int = 1000,
        tolerance: float = 1e-6, seed: int = 0) -> NMFResult:
    """Non-negative matrix factorization of ``activations`` (frames x muscles).

    Solved by hierarchical alternating least squares from ``restarts`` random starts; the
    factorization with the highest VAF is returned, weights normalized to sum to 1.
    """
    data = check_activations(activations)
    n_frames, n_muscles = data.shape
    if not 1 <= int(n_synergies) <= n_muscles:
        raise SettingsError(f"NMF: number of synergies {n_synergies} must be between 1 and "
                            f"the number of muscles ({n_muscles})")
    if restarts < 1:
        raise SettingsError(f"NMF: restarts must be >= 1, got {restarts}")
    rng = np.random.default_rng(seed)
    scale = np.sqrt(max(float(data.mean()), 1e-12) / n_synergies)
    best = None
    for _ in range(restarts):
        S0 = rng.uniform(0.0, 2.0 * scale, (n_frames, n_synergies))
        W0 = rng.uniform(0.0, 2.0 * scale, (n_synergies, n_muscles))
        S, W, iterations = _hals(data, S0, W0, max_iterations, tolerance)
        vaf = variance_accounted_for(data, S @ W)
        if best is None or vaf > best.vaf:
            best = NMFResult(W, S, vaf, iterations)
    # order synergies by the time of their peak activation, a readable convention
    order = np.argsort(np.argmax(best.synergy_activations, axis=0), kind="stable")
    return NMFResult(best.weights[order], best.synergy_activations[:, order], best.vaf,
                     best.iterations)


def vaf_curve(activations, counts=range(2, 9), restarts: int = 10, seed: int = 0,
              show_progress: bool = False) -> dict:
    """NMF for each synergy count in ``counts``: ``{count: NMFResult}``."""
    from .runtime import progress

    data = check_activations(activations)
    counts = [int(c) for c in counts if int(c) <= data.shape[1]]
    return {c: nmf(data, c, restarts=restarts, seed=seed + c)
            for c in progress(counts, desc="NMF", disable=not show_progress or None)}


def choose_synergy_count(curve: dict, threshold: float = 0.95) -> int:
    """The smallest synergy count whose VAF exceeds ``threshold`` (else the largest count)."""
    if not curve:
        raise SettingsError("choose_synergy_count: empty VAF curve")
    for count in sorted(curve):
        if curve[count].vaf > threshold:
            return count
    return max(curve)


def match_synergies(reference_weights, weights):
    """Pair the synergy vectors of ``weights`` with those of ``reference_weights``.

    Both are synergies x muscles. Returns ``(order, cosine)``: ``weights[order]`` is aligned
    with ``reference_weights`` (Hungarian assignment maximizing total cosine similarity) and
    ``cosine[p]`` is the cosine similarity of pair ``p``.
    """
    ref = np.asarray(reference_weights, float)
    est = np.asarray(weights, float)
    if ref.shape[1] != est.shape[1]:
        raise DataError(f"match_synergies: {ref.shape[1]} vs {est.shape[1]} muscles")
    ref_n = ref / np.maximum(np.linalg.norm(ref, axis=1, keepdims=True), 1e-300)
    est_n = est / np.maximum(np.linalg.norm(est, axis=1, keepdims=True), 1e-300)
    similarity = ref_n @ est_n.T
    rows, cols = linear_sum_assignment(-similarity)
    order = cols[np.argsort(rows)]
    return order, similarity[np.arange(len(order)), order]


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
    basis = BSpline.design_matrix(t, knots, degree).toarray()
    return basis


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


# ----------------------------------------------------------------------------------------
# Inputs of the synergy optimization
# ----------------------------------------------------------------------------------------


@dataclass
class NCPData:
    """Everything the synergy optimization needs, on common frames (SI units).

    ``muscle_tendon_lengths`` / ``muscle_tendon_velocities``: (frames, muscles) in m, m/s;
    ``moment_arms``: (frames, muscles, coordinates) in m; ``inverse_dynamics_moments``:
    (frames, coordinates) in N m; ``parameters``: calibrated muscle parameters of
    ``muscles`` (same order); ``activations``: a table (index = time) of the muscles with
    measured or estimated activations - muscles missing from it are "without data".
    """

    time: np.ndarray
    muscles: list
    coordinates: list
    muscle_tendon_lengths: np.ndarray
    muscle_tendon_velocities: np.ndarray
    moment_arms: np.ndarray
    inverse_dynamics_moments: np.ndarray
    parameters: object
    activations: pd.DataFrame
    source: dict = field(default_factory=dict)

    def __post_init__(self):
        self.time = np.asarray(self.time, float).ravel()
        self.muscles = [str(m) for m in self.muscles]
        self.coordinates = [str(c) for c in self.coordinates]
        n, m, c = self.time.size, len(self.muscles), len(self.coordinates)
        for name, shape in (("muscle_tendon_lengths", (n, m)), ("muscle_tendon_velocities", (n, m)),
                            ("moment_arms", (n, m, c)), ("inverse_dynamics_moments", (n, c))):
            value = np.asarray(getattr(self, name), float)
            if value.shape != shape:
                raise DataError(f"NCP input '{name}' has shape {value.shape}, expected {shape} "
                                f"({n} frames, {m} muscles, {c} coordinates)")
            if not np.all(np.isfinite(value)):
                idx = np.argwhere(~np.isfinite(value))[0]
                raise DataError(f"NCP input '{name}' is not finite at frame {idx[0]}",
                                column=(self.muscles[idx[1]] if name != "inverse_dynamics_moments"
                                        else self.coordinates[idx[1]]))
            setattr(self, name, value)
        if list(self.parameters.names) != self.muscles:
            raise ModelError("NCP: muscle parameters are for muscles "
                             f"{list(self.parameters.names)}, the data for {self.muscles}")
        acts = pd.DataFrame(self.activations)
        unknown = [col for col in acts.columns if col not in self.muscles]
        if unknown:
            raise DataError(f"activations of unknown muscle(s) {', '.join(map(str, unknown))} "
                            f"(model muscles: {', '.join(self.muscles)})")
        if len(acts) != n:
            raise DataError(f"activations have {len(acts)} frames, the other inputs {n}")
        check_activations(acts, "activations")
        self.activations = acts.clip(lower=0.0)

    @property
    def tracked_muscles(self) -> list:
        """Muscles with activation data, in model order."""
        return [m for m in self.muscles if m in self.activations.columns]

    @property
    def untracked_muscles(self) -> list:
        return [m for m in self.muscles if m not in self.activations.columns]


def _side_of(name: str) -> str:
    if name.endswith("_r"):
        return "RightLeg"
    if name.endswith("_l"):
        return "LeftLeg"
    return "Trunk"


def default_groups(muscles) -> dict:
    """Synergy groups by side: muscles ending in ``_r`` -> RightLeg, ``_l`` -> LeftLeg,
    others -> Trunk (groups without muscles are left out)."""
    groups: dict = {}
    for m in muscles:
        groups.setdefault(_side_of(m), []).append(m)
    return groups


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


def _initial_guess(data: NCPData, layout: _Layout, basis, rng, from_nmf: bool,
                   nmf_restarts: int, seed: int):
    weights, nodes = {}, {}
    tracked = set(data.tracked_muscles)
    mean_activation = float(np.mean(data.activations.to_numpy())) if tracked else 0.05
    for g, muscles in layout.groups.items():
        k, m = layout.k, len(muscles)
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
            B = rng.uniform(0.0, 2.0 * mean_activation * m / k, (layout.n_nodes, k))
        weights[g], nodes[g] = W, np.maximum(B, 1e-6)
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
        """Write the .sto files and ``personalization.json`` into ``folder``."""
        from .io import write_storage
        from .runtime import write_json

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        weights = self.synergy_weights.copy()
        weights.index = pd.Index(np.arange(1, len(weights) + 1, dtype=float), name="time")
        write_storage(folder / self.FILES["synergy_weights"], weights)
        for key in ("synergy_activations", "activations", "model_moments",
                    "inverse_dynamics_moments", "tracked_activations"):
            write_storage(folder / self.FILES[key], getattr(self, key))
        write_json(folder / "personalization.json", {
            "phase": "ncp",
            "synergy_labels": list(self.synergy_weights.index),
            "groups": self.groups,
            "nodes": {g: np.asarray(v).tolist() for g, v in self.nodes.items()},
            "metrics": self.metrics,
            "settings": self.settings,
            "files": self.FILES,
        })
        return folder

    @classmethod
    def load(cls, folder) -> "NCPResult":
        """Read a result written by :meth:`save`."""
        from .io import read_storage

        folder = Path(folder)
        meta_path = folder / "personalization.json"
        if not meta_path.is_file():
            raise DataError("NCP result: personalization.json not found", path=meta_path)
        meta = json.loads(meta_path.read_text())
        if meta.get("phase") != "ncp":
            raise DataError(f"not an NCP result (phase = {meta.get('phase')!r})", path=meta_path)
        tables = {}
        for key, name in cls.FILES.items():
            path = folder / name
            if not path.is_file():
                raise DataError("NCP result file missing", path=path)
            tables[key] = read_storage(path)
        weights = tables["synergy_weights"]
        weights.index = pd.Index(meta["synergy_labels"], name="synergy")
        tables["synergy_weights"] = weights
        return cls(groups=meta["groups"],
                   nodes={g: np.asarray(v) for g, v in meta["nodes"].items()},
                   metrics=meta["metrics"], settings=meta.get("settings", {}), **tables)


_SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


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
    solver = ca.nlpsol("ncp", "ipopt", {"x": x, "f": total, "g": g_expr}, {
        "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
        "ipopt.max_iter": int(max_iterations), "ipopt.tol": float(tolerance),
        "ipopt.linear_solver": "mumps",
    })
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
    from .runtime import progress

    for r in progress(range(done, restarts), total=restarts, initial=done,
                      desc=f"NCP {n_synergies} synergies", disable=not show_progress or None):
        t_start = _time.perf_counter()
        sol = solver(x0=starts[r], lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        stats = solver.stats()
        status = stats["return_status"]
        cost = float(sol["f"])
        entry = {"start": r, "status": status, "cost": cost, "iterations": stats["iter_count"],
                 "seconds": _time.perf_counter() - t_start}
        history.append(entry)
        if logger:
            logger.info("start %d: %s, cost %.6g, %d iterations, %.1f s", r, status, cost,
                        entry["iterations"], entry["seconds"])
        if status in _SUCCESS and cost < best_cost:
            best_x, best_cost = np.asarray(sol["x"]).ravel(), cost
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


def read_osimx_parameters(path, parameters):
    """``parameters`` with the calibrated values of an NMSM Pipeline ``.osimx`` file.

    Reads ``optimal_fiber_length``, ``tendon_slack_length`` and ``max_isometric_force`` of
    every ``RCNLMuscle`` in the file (m, m, N); muscles not in the file keep their values.
    """
    import xml.etree.ElementTree as ET

    from .muscle import MuscleParameters

    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise DataError(f"cannot read the .osimx file: {exc}", path=path) from None
    keys = ("max_isometric_force", "optimal_fiber_length", "tendon_slack_length")
    values = {k: np.array(getattr(parameters, k), float) for k in keys}
    index = {name: i for i, name in enumerate(parameters.names)}
    for muscle in root.iter("RCNLMuscle"):
        name = muscle.get("name")
        if name not in index:
            continue
        for k in keys:
            node = muscle.find(k)
            if node is None or node.text is None:
                continue
            try:
                values[k][index[name]] = float(node.text)
            except ValueError:
                raise DataError(f"muscle '{name}': {k} = {node.text!r} is not a number",
                                path=path) from None
    return MuscleParameters(list(parameters.names), values["max_isometric_force"],
                            values["optimal_fiber_length"], values["tendon_slack_length"],
                            parameters.pennation_angle_at_optimal,
                            parameters.max_contraction_velocity)


def read_mtp_parameters(path, parameters):
    """``parameters`` with the calibrated values of an nmsm MTP result.

    ``path`` is the MTP results folder or its ``personalization.json``; its ``muscles``
    and ``parameters`` (optimal_fiber_length, tendon_slack_length, max_isometric_force;
    m, m, N) replace those of the listed muscles.
    """
    from .muscle import MuscleParameters

    path = Path(path)
    if path.is_dir():
        path = path / "personalization.json"
    try:
        meta = json.loads(path.read_text())
        muscles, values = meta["muscles"], meta["parameters"]
    except (OSError, ValueError, KeyError) as exc:
        raise DataError(f"not an MTP result ({exc})", path=path) from None
    keys = ("max_isometric_force", "optimal_fiber_length", "tendon_slack_length")
    out = {k: np.array(getattr(parameters, k), float) for k in keys}
    index = {name: i for i, name in enumerate(parameters.names)}
    for k in keys:
        if k not in values:
            raise DataError(f"MTP result has no '{k}'", path=path)
        for name, v in zip(muscles, values[k]):
            if name in index:
                out[k][index[name]] = float(v)
    return MuscleParameters(list(parameters.names), out["max_isometric_force"],
                            out["optimal_fiber_length"], out["tendon_slack_length"],
                            parameters.pennation_angle_at_optimal,
                            parameters.max_contraction_velocity)


def load_ncp_data(model, activations, inverse_dynamics, muscle_analysis, trial, coordinates,
                  muscle_parameters=None, muscles=None, untracked_muscles=(),
                  max_contraction_velocity_factor=10.0, surrogate=None,
                  kinematics=None) -> NCPData:
    """Read the inputs of the synergy optimization from files.

    ``model``: the .osim (muscle names, pennation angles, and Hill parameters unless
    ``muscle_parameters`` is given: an NMSM Pipeline ``.osimx`` or an nmsm MTP results
    folder/``personalization.json``). ``activations``: .sto of the activations to track
    (muscles missing from it, or listed in ``untracked_muscles``, count as without data).
    ``inverse_dynamics``: .sto with ``<coordinate>_moment`` columns; its frames are the
    frames of the problem. ``muscle_analysis``: folder with OpenSim MuscleAnalysis output
    ``<trial>_Length.sto``, ``<trial>_Velocity.sto``, ``<trial>_MomentArm_<coordinate>.sto``.
    ``muscles``: default, all muscles in the muscle-analysis length file that the model has.

    With ``surrogate`` (a :class:`nmsm.surrogate.MuscleSurrogate` or its ``.json``) and
    ``kinematics`` (.sto/.mot of the joint angles, e.g. inverse kinematics) the lengths,
    moment arms and velocities come from the polynomial surrogate instead (velocities from
    the central-difference joint velocities); ``muscle_analysis`` and ``trial`` are then
    not used (pass None).
    """
    from .muscle import MuscleParameters
    from .opensim_bridge import call

    model = Path(model)
    coordinates = list(coordinates)
    inverse_path = Path(inverse_dynamics)
    inverse = read_table(inverse_path)
    time = inverse.index.to_numpy(float)
    info = call("model_info", str(model))
    model_muscles = [m["name"] for m in info["muscles"]]
    if surrogate is not None:
        geometry = surrogate_geometry(surrogate, kinematics, model, time, coordinates)
        available = geometry["muscles"]
        where = f"surrogate ({geometry['source']})"
    else:
        ma = Path(muscle_analysis)
        length_path = ma / f"{trial}_Length.sto"
        lengths = on_frames(read_table(length_path), time, length_path)
        available = list(lengths.columns)
        where = str(length_path)
    if muscles is None:
        muscles = [m for m in model_muscles if m in available]
    unknown = [m for m in muscles if m not in model_muscles]
    if unknown:
        raise ModelError(f"{model}: no muscle(s) named {', '.join(unknown)}")
    if not muscles:
        raise DataError(f"no muscle of the model has geometry in {where}")
    missing = [m for m in muscles if m not in available]
    if missing:
        raise DataError(f"no geometry for muscle(s) {', '.join(missing)} in {where}")
    params = MuscleParameters.from_osim(model, muscles)
    params = MuscleParameters(params.names, params.max_isometric_force,
                              params.optimal_fiber_length, params.tendon_slack_length,
                              params.pennation_angle_at_optimal,
                              np.full(len(muscles), float(max_contraction_velocity_factor)))
    if muscle_parameters:
        source = Path(muscle_parameters)
        if source.suffix.lower() == ".osimx":
            params = read_osimx_parameters(source, params)
        else:
            params = read_mtp_parameters(source, params)
    if surrogate is not None:
        cols = [geometry["muscles"].index(m) for m in muscles]
        length_values = geometry["lengths"][:, cols]
        velocity_values = geometry["velocities"][:, cols]
        arm_values = geometry["moment_arms"][:, cols, :]
        ma = f"surrogate {geometry['source']}, kinematics {kinematics}"
    else:
        velocity_path = ma / f"{trial}_Velocity.sto"
        velocities = on_frames(read_table(velocity_path), time, velocity_path)
        arms = []
        for c in coordinates:
            arm_path = ma / f"{trial}_MomentArm_{c}.sto"
            arms.append(pick_columns(on_frames(read_table(arm_path), time, arm_path), muscles,
                              arm_path))
        length_values = pick_columns(lengths, muscles, length_path)
        velocity_values = pick_columns(velocities, muscles, velocity_path)
        arm_values = np.stack(arms, axis=2)
    activation_path = Path(activations)
    acts = on_frames(read_table(activation_path), time, activation_path)
    untracked = set(untracked_muscles)
    unknown = untracked - set(muscles)
    if unknown:
        raise SettingsError(f"untracked muscle(s) not in the problem: {', '.join(sorted(unknown))}")
    tracked = [m for m in muscles if m in acts.columns and m not in untracked]
    return NCPData(
        time=time, muscles=muscles, coordinates=coordinates,
        muscle_tendon_lengths=length_values, muscle_tendon_velocities=velocity_values,
        moment_arms=arm_values,
        inverse_dynamics_moments=pick_columns(inverse, coordinates, inverse_path,
                                       suffixes=("_moment", "")),
        parameters=params, activations=acts[tracked],
        source={"model": str(model), "activations": str(activation_path),
                "inverse_dynamics": str(inverse_path), "muscle_analysis": str(ma),
                "trial": trial, "muscle_parameters": str(muscle_parameters or model)},
    )


def surrogate_geometry(surrogate, kinematics, model, time, coordinates) -> dict:
    """Lengths, velocities, moment arms over ``time`` from a muscle-geometry surrogate."""
    from .io import read_storage
    from .surrogate import MuscleSurrogate

    if isinstance(surrogate, MuscleSurrogate):
        sur, source = surrogate, "in memory"
    else:
        sur, source = MuscleSurrogate.load(surrogate), str(surrogate)
    if kinematics is None:
        raise SettingsError("a muscle surrogate needs the kinematics (joint angles) file")
    kin_path = Path(kinematics)
    if not kin_path.is_file():
        raise DataError("kinematics file not found", path=kin_path)
    kin = on_frames(read_storage(kin_path, model=str(model), to_radians=True), time, kin_path)
    q = pick_columns(kin, sur.coordinate_names, kin_path)
    qdot = np.gradient(q, time, axis=0)
    missing = [c for c in coordinates if c not in sur.coordinate_names]
    if missing:
        raise ModelError(f"surrogate {source} has no coordinate(s) {', '.join(missing)} "
                         f"(it has {', '.join(sur.coordinate_names)})")
    lengths, arms, velocities = sur.geometry(q, qdot)
    index = [sur.coordinate_names.index(c) for c in coordinates]
    return {"muscles": list(sur.muscle_names), "lengths": lengths, "velocities": velocities,
            "moment_arms": arms[:, :, index], "source": source}


def sample_data(source: str = "reference_ncp") -> NCPData:
    """The sample subject's right-leg problem (9 muscles, hip/knee/ankle flexion, gait_1).

    ``source="reference_ncp"``: the activations the reference pipeline's NCP tracked and
    the muscle parameters it used (``reference_results/ncp/NCPResultsV1``: its
    ``combinedActivations`` and ``.osimx``, the output of an MTP run). ``"reference_mtp"``:
    the published MTP results ``reference_results/mtp/MTPResultsV2`` (activations and
    ``.osimx``).
    """
    from .datasets import uf_subject_3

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


def data_from_mtp(result, trial, model_parameters) -> NCPData:
    """NCP inputs from an nmsm MTP result (:class:`nmsm.mtp.MTPResult`) on its trial.

    ``trial``: the :class:`nmsm.mtp.Trial` the result was calibrated on (cycle frames,
    muscle-tendon lengths m, velocities m/s, moment arms m, inverse-dynamics moments N m);
    ``model_parameters``: the model's :class:`nmsm.muscle.MuscleParameters` (pennation
    angles, maximum contraction velocity). The calibrated optimal fibre lengths, tendon
    slack lengths and maximum isometric forces replace the model's; the result's
    activations of every muscle (EMG-driven or synergy-extrapolated) are the tracking
    targets. Activations down to ``-NEGATIVE_ACTIVATION_TOLERANCE`` count as 0.
    """
    muscles, coordinates = list(result.muscles), list(result.coordinates)
    if muscles != list(trial.muscles):
        raise DataError(f"MTP result muscles {muscles} differ from the trial's "
                        f"{list(trial.muscles)}")
    if coordinates != list(trial.coordinates):
        raise DataError(f"MTP result coordinates {coordinates} differ from the trial's "
                        f"{list(trial.coordinates)}")
    time = np.asarray(trial.time, float)
    if len(result.time) != len(time) or not np.allclose(result.time, time, atol=1e-6):
        raise DataError(f"MTP result frames ({len(result.time)}, {result.time[0]:.4f}-"
                        f"{result.time[-1]:.4f} s) are not the trial's ({len(time)}, "
                        f"{time[0]:.4f}-{time[-1]:.4f} s)")
    activations = pd.DataFrame(np.asarray(result.activations, float),
                               index=pd.Index(time, name="time"), columns=muscles)
    lowest = float(activations.to_numpy().min())
    return NCPData(
        time=time, muscles=muscles, coordinates=coordinates,
        muscle_tendon_lengths=trial.muscle_tendon_lengths,
        muscle_tendon_velocities=trial.muscle_tendon_velocities,
        moment_arms=trial.moment_arms, inverse_dynamics_moments=trial.joint_moments,
        parameters=result.muscle_parameters(model_parameters), activations=activations,
        source={"activations": "nmsm MTP result", "trial": trial.name,
                "mtp_moment_rmse": {c: float(v) for c, v in result.rmse.items()},
                "lowest_mtp_activation": lowest},
    )


def sample_mtp(residual_excitations: bool = True):
    """Run nmsm's MTP on the sample subject, the set-up of chapter 3: 9 muscles of
    ``UF_Subject_3_reduced_muscles.osim``, hip/knee/ankle flexion of gait_1, groups and
    synergy extrapolation of the reference's ``MTPSettingsV1.xml``, passive-moment length
    initialization, nmsm's default cost terms (about 5 s).

    Returns ``(result, setup)`` (:class:`nmsm.mtp.MTPResult`, :class:`nmsm.mtp.Setup`).
    ``residual_excitations=False``: synergy excitations only for the muscle without EMG.
    """
    from . import mtp
    from .datasets import uf_subject_3

    root = uf_subject_3()
    setup = mtp.setup_from_reference(
        root / "reference_results" / "mtp" / "MTPSettingsV1.xml",
        root / "models" / "UF_Subject_3_reduced_muscles.osim", root / "preprocessed",
        root / "passive_moments", residual_excitations=residual_excitations)
    lengths = mtp.initialize_lengths(setup.trial, setup.passive_trials, setup.params)
    result = mtp.calibrate(setup.trial, setup.params, setup.emg_map, setup.options,
                           setup.passive_trials, lengths, progress=False)
    return result, setup


def sample_chain(residual_excitations: bool = True):
    """The pipeline's chain on the sample subject: :func:`sample_mtp`, then its activations
    and calibrated parameters as NCP inputs. Returns ``(ncp_data, mtp_result)``."""
    result, setup = sample_mtp(residual_excitations)
    return data_from_mtp(result, setup.trial, setup.params), result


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
results_directory = "ncp_results"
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
    results = resolve_path(settings, "results_directory", must_exist=False)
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
    checkpoint = Checkpoint(results, "ncp_checkpoint")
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
