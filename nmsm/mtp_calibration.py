"""The EMG-driven model of muscle-tendon personalization (MTP) and its calibration.

:func:`evaluate_model` maps the design variables (numpy or CasADi) to excitations,
activations, normalized fibre lengths, muscle-tendon forces and joint moments of an
:class:`~nmsm.mtp_data.MTPTrial` (model in the :mod:`nmsm.mtp` docstring);
:func:`synergy_excitations` builds the synergy commands of the muscles without EMG
(:func:`nmsm.synergies.nmf`); :func:`initialize_lengths` scales optimal fibre and tendon
slack lengths to published passive moments; :func:`personalize` (old name ``calibrate``)
minimizes the sum of the squared cost-term residuals with ``scipy.optimize.least_squares``
and CasADi's exact Jacobian and returns an :class:`~nmsm.mtp_data.MTPResult`.

Units: SI (s, m, N, N m, rad).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import time as _time
from dataclasses import dataclass

import numpy as np

from . import muscle as _muscle
from .errors import DataError, SettingsError, SolverError
from .mtp_data import (DEFAULT_BOUNDS, DEFAULT_INITIAL, VARIABLES, CostTerm, MTPOptions,
                       MTPResult, MTPTrial, PassiveTrial, jsonable)
from .muscle import MuscleParameters
from .synergies import nmf

# ================================================================== synergy commands
def synergy_excitations(emg, n_synergies, seed=0):
    """Synergy excitations (frames x k, each scaled to a maximum of 1) of the measured
    EMG (frames x channels) by non-negative matrix factorization, and its VAF."""
    result = nmf(np.clip(np.asarray(emg, float), 0.0, None), int(n_synergies), restarts=5,
                 seed=seed)
    commands = result.synergy_activations
    peak = commands.max(axis=0)
    peak = np.where(peak > 0, peak, 1.0)
    return commands / peak[None, :], result.vaf


# ================================================================== the calibration problem
def _ca():
    import casadi

    return casadi


class _Layout:
    """Maps the design vector (scaled to [0, 1]) to per-muscle values of every variable."""

    def __init__(self, muscles, options: MTPOptions, n_commands=0):
        self.muscles = list(muscles)
        self.options = options
        index = {n: i for i, n in enumerate(self.muscles)}
        owner = {}  # muscle -> group name for shared variables
        for group, members in options.shared_groups.items():
            for name in members:
                if name not in index:
                    raise SettingsError(f"MTP: shared group '{group}' names unknown muscle "
                                        f"'{name}'")
                owner.setdefault(name, group)
        self.entries = []   # (variable, [muscle indices], lower, upper, initial)
        for v in VARIABLES:
            if not options.optimize[v]:
                continue
            lo, hi = options.bounds[v]
            seen = {}
            for i, name in enumerate(self.muscles):
                if v == "emg_scale" and name in options.synergy_muscles:
                    continue  # fixed to 1: the synergy weights carry the scale
                key = owner[name] if (v in options.shared_variables and name in owner) else name
                if key in seen:
                    self.entries[seen[key]][1].append(i)
                    continue
                seen[key] = len(self.entries)
                self.entries.append([v, [i], lo, hi, self._initial(v, name)])
        # synergy weights: (kind, muscle index, synergy k, lower, upper, initial)
        self.synergy_entries = []
        for name in options.synergy_muscles:
            for k in range(n_commands):
                lo, hi = options.synergy_weight_bounds
                self.synergy_entries.append(("extrapolation", index[name], k, lo, hi,
                                             1.0 / n_commands))
        if options.residual_excitations and n_commands:
            for i, name in enumerate(self.muscles):
                if name in options.synergy_muscles:
                    continue
                lo, hi = options.residual_weight_bounds
                for k in range(n_commands):
                    self.synergy_entries.append(("residual", i, k, lo, hi, 0.0))
        self.n = len(self.entries) + len(self.synergy_entries)

    def _initial(self, variable, name):
        value = self.options.initial[variable]
        if isinstance(value, dict):
            value = value.get(name, DEFAULT_INITIAL[variable])
        lo, hi = self.options.bounds[variable]
        return float(np.clip(value, lo, hi))

    def initial_vector(self):
        x = [(e[4] - e[2]) / (e[3] - e[2]) for e in self.entries]
        x += [float(np.clip((init - lo) / (hi - lo), 0, 1))
              for (_, _, _, lo, hi, init) in self.synergy_entries]
        return np.array(x)

    def values(self, x):
        """Per-muscle value vectors (CasADi or numpy) of every variable, and the synergy
        weights: {"extrapolation"|"residual": {muscle index: {k: weight}}}."""
        symbolic = _muscle.is_casadi(x)
        out = {}
        for v in VARIABLES:
            base = np.array([self._initial(v, n) for n in self.muscles])
            if v == "emg_scale":
                base[[self.muscles.index(n) for n in self.options.synergy_muscles]] = 1.0
            out[v] = [float(b) for b in base]
        for j, (v, idx, lo, hi, _) in enumerate(self.entries):
            value = lo + (hi - lo) * x[j]
            for i in idx:
                out[v][i] = value
        weights = {"extrapolation": {}, "residual": {}}
        offset = len(self.entries)
        for j, (kind, i, k, lo, hi, _) in enumerate(self.synergy_entries):
            weights[kind].setdefault(i, {})[k] = lo + (hi - lo) * x[offset + j]
        if symbolic:
            ca = _ca()
            out = {v: ca.vertcat(*vals) for v, vals in out.items()}
        else:
            out = {v: np.array([float(val) for val in vals]) for v, vals in out.items()}
        return out, weights

    def describe(self):
        """Names of the design-vector entries (for reports and bound checks)."""
        names = []
        for v, idx, *_ in self.entries:
            names.append((v, [self.muscles[i] for i in idx]))
        for kind, i, k, *_ in self.synergy_entries:
            label = "synergy_weight" if kind == "extrapolation" else "residual_weight"
            names.append((f"{label}_{k + 1}", [self.muscles[i]]))
        return names


def _combine(delayed, w, symbolic):
    """delayed (n, k) @ w (k weights) in numpy or CasADi."""
    if symbolic or _muscle.is_casadi(delayed) or any(_muscle.is_casadi(v) for v in w):
        ca = _ca()
        if not _muscle.is_casadi(delayed):
            delayed = ca.DM(delayed)
        return ca.mtimes(delayed, ca.vertcat(*w))
    return (np.asarray(delayed) @ np.array([float(v) for v in w])).ravel()


def _delay(signal, time_step, delay, max_delay):
    """``signal`` (n, k) on a uniform grid, delayed by ``delay`` s (numpy or CasADi).

    Numbers: :func:`nmsm.muscle.excitation_from_emg` (linear interpolation, the first
    sample held before the start). CasADi: the same linear interpolation written as a
    sum of shifted copies with hat-function weights :math:`\\max(0, 1 - |d/\\Delta t - j|)`,
    a small sparse expression (OpenSim-free, interpolant-free) whose Jacobian is cheap even
    for many muscles; ``max_delay`` (s) bounds the shifts needed.
    """
    signal = np.asarray(signal, float)
    if signal.ndim == 1:
        signal = signal[:, None]
    n = signal.shape[0]
    if not _muscle.is_casadi(delay):
        grid = time_step * np.arange(n)
        return _muscle.excitation_from_emg(signal, grid, float(delay), 1.0, grid)
    ca = _ca()
    shifts = int(np.ceil(max_delay / time_step + 1e-9)) + 1
    rows = np.clip(np.arange(n)[:, None] - np.arange(shifts + 1)[None, :], 0, n - 1)
    hat = ca.vertcat(*[ca.fmax(0, 1 - ca.fabs(delay / time_step - j))
                       for j in range(shifts + 1)])
    return ca.horzcat(*[ca.mtimes(ca.DM(signal[rows, c]), hat) for c in range(signal.shape[1])])


def _excitations(trial: MTPTrial, emg_by_muscle, values, weights, commands, symbolic,
                 max_delay=DEFAULT_BOUNDS["electromechanical_delay"][1]):
    """Excitations (n_pad, m) on the padded frames (numpy or CasADi), and the residual
    (synergy-based) part of the measured muscles' excitations (dict muscle index -> col)."""
    dt = trial.time_step
    delay = values["electromechanical_delay"]
    scale = values["emg_scale"]
    extrapolation = weights.get("extrapolation", {})
    residual_w = weights.get("residual", {})
    cols, residuals = [], {}
    for i in range(len(trial.muscles)):
        d_i = delay[i]
        if i in extrapolation or i in residual_w:
            delayed = _delay(commands, dt, d_i, max_delay)
        if i in extrapolation:
            w = extrapolation[i]
            col = _combine(delayed, [w[k] for k in range(commands.shape[1])], symbolic)
        else:
            col = _delay(emg_by_muscle[:, i], dt, d_i, max_delay) * scale[i]
            if not _muscle.is_casadi(col):
                col = np.asarray(col, float).ravel()
            if i in residual_w:
                w = residual_w[i]
                residuals[i] = _combine(delayed, [w[k] for k in range(commands.shape[1])],
                                        symbolic)
                col = col + residuals[i]
        cols.append(col)
    if symbolic:
        ca = _ca()
        return ca.horzcat(*[c if _muscle.is_casadi(c) else ca.DM(np.asarray(c).reshape(-1, 1))
                            for c in cols]), residuals
    return np.column_stack([np.asarray(c, float).ravel() for c in cols]), residuals


def _padded_emg(trial: MTPTrial, emg_map: dict):
    """EMG on the padded frames, one column per muscle (zeros for synergy muscles) and all
    measured channels used (for synergy extraction)."""
    t_pad = trial.padded_time()
    on_pad = np.column_stack([np.interp(t_pad, trial.emg_time, trial.emg[:, j])
                              for j in range(trial.emg.shape[1])])
    by_muscle = np.zeros((len(t_pad), len(trial.muscles)))
    for i, name in enumerate(trial.muscles):
        ch = emg_map.get(name)
        if ch is not None:
            by_muscle[:, i] = on_pad[:, trial.emg_channels.index(ch)]
    used = sorted({emg_map[n] for n in trial.muscles if emg_map.get(n) is not None},
                  key=trial.emg_channels.index)
    measured = on_pad[:, [trial.emg_channels.index(c) for c in used]]
    return by_muscle, measured


def evaluate_model(trial: MTPTrial, params: MuscleParameters, values: dict, emg_map: dict,
                   weights=None, commands=None, pennation="constant_angle",
                   max_delay=DEFAULT_BOUNDS["electromechanical_delay"][1]):
    """The EMG-driven model on one trial (numpy or CasADi, following ``values``).

    ``values``: variable -> per-muscle vector (:data:`VARIABLES`); ``weights``: muscle
    index -> {synergy k: weight} for synergy-extrapolated muscles, with ``commands`` the
    synergy excitations on the padded frames; ``max_delay`` (s) the largest delay a
    symbolic delay may take (its upper bound). Returns a dict of (n, m) / (n, c) arrays:
    excitations, activations, normalized_fiber_lengths, normalized_fiber_velocities,
    forces, passive_forces, moments.
    """
    weights = weights or {}
    symbolic = any(_muscle.is_casadi(v) for v in values.values()) or any(
        _muscle.is_casadi(w) for kind in weights.values() for ws in kind.values()
        for w in ws.values())
    emg_by_muscle, _ = _padded_emg(trial, emg_map)
    e_pad, residual_pad = _excitations(trial, emg_by_muscle, values, weights, commands,
                                       symbolic, max_delay)
    u_pad = _muscle.activation_dynamics(e_pad, trial.time_step, values["activation_time_constant"])
    cyc = trial.cycle_slice()
    u = u_pad[cyc.start:cyc.stop, :]
    a = _muscle.nonlinear_activation(u, values["activation_shape_factor"])
    lopt = params.optimal_fiber_length * values["optimal_fiber_length_scale"] if not symbolic \
        else _ca().DM(params.optimal_fiber_length) * values["optimal_fiber_length_scale"]
    lts = params.tendon_slack_length * values["tendon_slack_length_scale"] if not symbolic \
        else _ca().DM(params.tendon_slack_length) * values["tendon_slack_length_scale"]
    lm = _muscle.normalized_fiber_length(trial.muscle_tendon_lengths, lopt, lts,
                                         params.pennation_angle_at_optimal, pennation)
    vm = _muscle.normalized_fiber_velocity(trial.muscle_tendon_velocities, lopt,
                                           params.pennation_angle_at_optimal,
                                           params.max_contraction_velocity, pennation,
                                           trial.muscle_tendon_lengths, lts)
    forces = _muscle.muscle_tendon_force(a, trial.muscle_tendon_lengths,
                                         trial.muscle_tendon_velocities, params, pennation,
                                         optimal_fiber_length=lopt, tendon_slack_length=lts)
    passive = _muscle.passive_muscle_force(trial.muscle_tendon_lengths, params, pennation,
                                           optimal_fiber_length=lopt, tendon_slack_length=lts)
    moments = _muscle.muscle_moments(forces, trial.moment_arms)
    residuals = {i: r[cyc.start:cyc.stop] for i, r in residual_pad.items()}
    return dict(excitations=e_pad[cyc.start:cyc.stop, :], activations=a,
                residual_excitations=residuals,
                normalized_fiber_lengths=lm, normalized_fiber_velocities=vm, forces=forces,
                passive_forces=passive, moments=moments)


def passive_moments(trial: PassiveTrial, params: MuscleParameters, lopt=None, lts=None,
                    pennation="constant_angle"):
    """Joint moments (n, c) N m of the muscles' passive forces in a passive trial."""
    force = _muscle.passive_muscle_force(trial.muscle_tendon_lengths, params, pennation,
                                         optimal_fiber_length=lopt, tendon_slack_length=lts)
    return _muscle.muscle_moments(force, trial.moment_arms)


def _term(residual, term: CostTerm, center=0.0):
    """(value - centre) / allowable / sqrt(count), flattened (CasADi or numpy)."""
    c = center if term.error_center is None else term.error_center
    if _muscle.is_casadi(residual):
        ca = _ca()
        r = ca.vec(residual)
        return (r - c) / term.allowable_error / np.sqrt(r.numel())
    r = np.ravel(np.asarray(residual, float))
    return (r - c) / term.allowable_error / np.sqrt(r.size)


def _hinge(x):
    if _muscle.is_casadi(x):
        return _ca().fmax(x, 0)
    return np.maximum(x, 0)


def _group_deviation(values, groups, muscles):
    """Each member's value minus its group mean, for groups of two or more muscles.

    ``values``: one entry per muscle (numbers, arrays or CasADi expressions)."""
    out = []
    for members in groups.values():
        idx = [muscles.index(n) for n in members if n in muscles]
        if len(idx) < 2:
            continue
        vals = [values[i] for i in idx]
        mean = sum(vals[1:], vals[0]) / len(vals)
        out += [v - mean for v in vals]
    return out


# ================================================================== length initialization
@dataclass
class LengthInitialization:
    """Result of :func:`initialize_lengths`: scale factors applied to the model's optimal
    fibre and tendon slack lengths, and the passive moments before/after."""

    muscles: list
    optimal_fiber_length_scale: np.ndarray
    tendon_slack_length_scale: np.ndarray
    passive_rmse_before: float
    passive_rmse_after: float
    cost: float


def initialize_lengths(trial: MTPTrial, passive_trials: list, params: MuscleParameters,
                       allowable_passive_moment=2.0, allowable_optimal_fiber_length=0.3,
                       allowable_tendon_slack_length=1.0, min_normalized_fiber_length=0.6,
                       max_normalized_fiber_length=(1.0, 1.2), allowable_fiber_length=0.03,
                       bounds=(0.5, 2.0), pennation="constant_angle",
                       max_iterations=200) -> LengthInitialization:
    """Muscle-tendon length initialization from passive joint moments.

    Scales optimal fibre lengths and tendon slack lengths (one factor each per muscle,
    bounded by ``bounds``) so that (i) the passive muscle moments reproduce the measured
    passive joint moments (allowable error N m), (ii) the scale factors stay near 1, and
    (iii) over the walking cycle each muscle's normalized fibre length has its maximum in
    ``max_normalized_fiber_length`` and its minimum above ``min_normalized_fiber_length``
    (allowable error ``allowable_fiber_length``; a smooth maximum is used).
    """
    from scipy.optimize import least_squares

    ca = _ca()
    m = len(params)
    x = ca.SX.sym("x", 2 * m)
    lo, hi = bounds
    s_lopt = lo + (hi - lo) * x[:m]
    s_lts = lo + (hi - lo) * x[m:]
    lopt = ca.DM(params.optimal_fiber_length) * s_lopt
    lts = ca.DM(params.tendon_slack_length) * s_lts
    residuals = []
    n_passive = sum(p.joint_moments.size for p in passive_trials)
    for p in passive_trials:
        model = passive_moments(p, params, lopt, lts, pennation)
        residuals.append(ca.vec(model - ca.DM(p.joint_moments)) / allowable_passive_moment
                         / np.sqrt(max(n_passive, 1)))
    residuals.append((s_lopt - 1) / allowable_optimal_fiber_length / np.sqrt(m))
    residuals.append((s_lts - 1) / allowable_tendon_slack_length / np.sqrt(m))
    lm = _muscle.normalized_fiber_length(trial.muscle_tendon_lengths, lopt, lts,
                                         params.pennation_angle_at_optimal, pennation)
    beta = 100.0
    smax = []
    for i in range(m):
        col = lm[:, i]
        top = ca.mmax(col)
        smax.append(top + ca.log(ca.sum1(ca.exp(beta * (col - top)))) / beta)
    smax = ca.vertcat(*smax)
    low_max, high_max = max_normalized_fiber_length
    residuals.append(ca.fmax(low_max - smax, 0) / allowable_fiber_length / np.sqrt(m))
    residuals.append(ca.fmax(smax - high_max, 0) / allowable_fiber_length / np.sqrt(m))
    residuals.append(ca.vec(ca.fmax(min_normalized_fiber_length - lm, 0))
                     / allowable_fiber_length / np.sqrt(lm.numel()))
    r = ca.vertcat(*residuals)
    fun = ca.Function("mtli_r", [x], [r])
    jac = ca.Function("mtli_j", [x], [ca.jacobian(r, x)])
    x0 = np.full(2 * m, (1.0 - lo) / (hi - lo))

    def passive_rmse(xv):
        sl, st = lo + (hi - lo) * xv[:m], lo + (hi - lo) * xv[m:]
        err = [passive_moments(p, params, params.optimal_fiber_length * sl,
                               params.tendon_slack_length * st, pennation) - p.joint_moments
               for p in passive_trials]
        return float(np.sqrt(np.mean(np.concatenate([e.ravel() for e in err]) ** 2)))

    sol = least_squares(lambda v: np.asarray(fun(v)).ravel(), x0,
                        jac=lambda v: np.asarray(jac(v)), bounds=(0.0, 1.0),
                        method="trf", max_nfev=max_iterations, xtol=1e-10, ftol=1e-10)
    return LengthInitialization(list(params.names), lo + (hi - lo) * sol.x[:m],
                                lo + (hi - lo) * sol.x[m:], passive_rmse(x0),
                                passive_rmse(sol.x), float(2 * sol.cost))


def _rmse(model, data, coordinates):
    err = np.sqrt(np.mean((np.asarray(model) - np.asarray(data)) ** 2, axis=0))
    return {c: float(e) for c, e in zip(coordinates, err)}


def personalize(trial: MTPTrial, params: MuscleParameters, emg_map: dict,
              options: MTPOptions | None = None, passive_trials=None,
              length_initialization: LengthInitialization | None = None,
              checkpoint=None, progress=True, logger=None) -> MTPResult:
    """Calibrate the EMG-driven model of ``trial`` (see the :mod:`nmsm.mtp` docstring).

    ``params``: Hill parameters of ``trial.muscles`` (e.g. ``MuscleParameters.from_osim``);
    ``emg_map``: muscle -> EMG channel (muscles missing from it must be listed in
    ``options.synergy_muscles``); ``passive_trials`` for the passive-moment term;
    ``length_initialization``: its scale factors become the new reference lengths (the
    calibrated scale factors multiply them); ``checkpoint``: a
    :class:`nmsm.runtime.Checkpoint` to resume from and to save the iterate to.
    """
    t_start = _time.perf_counter()
    from scipy.optimize import least_squares

    from .runtime import checkpoint_interval, progress as progress_bar

    ca = _ca()
    options = options or MTPOptions()
    params = params.subset(trial.muscles)
    muscles, coordinates = trial.muscles, trial.coordinates
    for name in muscles:
        if name not in emg_map and name not in options.synergy_muscles:
            raise SettingsError(f"MTP: muscle '{name}' has no EMG channel and is not listed "
                                "for synergy extrapolation")
    for name in options.synergy_muscles:
        if name not in muscles:
            raise SettingsError(f"MTP: synergy muscle '{name}' is not among the trial's muscles")
    emg_map = {k: v for k, v in emg_map.items() if k not in options.synergy_muscles}
    for name, ch in emg_map.items():
        if name in muscles and ch not in trial.emg_channels:
            raise DataError(f"trial '{trial.name}': EMG channel '{ch}' of muscle '{name}' "
                            "is not in the EMG data", column=ch)
    model_parameters = {"optimal_fiber_length": params.optimal_fiber_length.copy(),
                        "tendon_slack_length": params.tendon_slack_length.copy(),
                        "max_isometric_force": params.max_isometric_force.copy()}
    length_info = {}
    if length_initialization is not None:
        params = params.scaled(length_initialization.optimal_fiber_length_scale,
                               length_initialization.tendon_slack_length_scale)
        length_info = {
            "optimal_fiber_length_scale": length_initialization.optimal_fiber_length_scale,
            "tendon_slack_length_scale": length_initialization.tendon_slack_length_scale,
            "passive_rmse_before": length_initialization.passive_rmse_before,
            "passive_rmse_after": length_initialization.passive_rmse_after}

    # synergy commands for muscles without EMG
    commands, vaf = None, None
    if options.synergy_muscles or options.residual_excitations:
        _, measured = _padded_emg(trial, emg_map)
        commands, vaf = synergy_excitations(measured, options.n_synergies)
    layout = _Layout(muscles, options, 0 if commands is None else commands.shape[1])
    x = ca.SX.sym("x", layout.n)
    values, weights = layout.values(x)
    out = evaluate_model(trial, params, values, emg_map, weights, commands, options.pennation,
                         options.bounds["electromechanical_delay"][1])
    x0 = layout.initial_vector()
    v0, w0 = layout.values(x0)
    initial_out = evaluate_model(trial, params, v0, emg_map, w0, commands, options.pennation)
    lm0 = np.asarray(initial_out["normalized_fiber_lengths"], float)

    terms = options.cost_terms
    res = []  # (term name, residual vector)

    def add(name, residual):
        res.append((name, residual))

    if terms["inverse_dynamics_joint_moment"].enabled:
        add("inverse_dynamics_joint_moment", _term(out["moments"] - ca.DM(trial.joint_moments),
                         terms["inverse_dynamics_joint_moment"]))
    if passive_trials and terms["passive_joint_moment"].enabled:
        lopt = ca.DM(params.optimal_fiber_length) * values["optimal_fiber_length_scale"]
        lts = ca.DM(params.tendon_slack_length) * values["tendon_slack_length_scale"]
        step = max(1, int(options.passive_frame_step))
        errs = [ca.vec(passive_moments(p, params, lopt, lts, options.pennation)
                       - ca.DM(p.joint_moments))
                for p in _passive_subset(passive_trials, muscles, coordinates, step)]
        add("passive_joint_moment", _term(ca.vertcat(*errs), terms["passive_joint_moment"]))
    for v in VARIABLES:
        term = terms[v]
        if not (term.enabled and options.optimize[v]):
            continue
        idx = [i for i, n in enumerate(muscles)
               if not (v == "emg_scale" and n in options.synergy_muscles)]
        center = v0[v][idx] if term.error_center is None else term.error_center
        vec = ca.vertcat(*[values[v][i] for i in idx])
        add(v, (vec - ca.DM(np.broadcast_to(center, (len(idx),))))
                   / term.allowable_error / np.sqrt(len(idx)))
    lm = out["normalized_fiber_lengths"]
    if terms["normalized_fiber_length"].enabled:
        add("normalized_fiber_length", _term(lm - ca.DM(lm0), terms["normalized_fiber_length"]))
    if terms["normalized_fiber_length_limits"].enabled:
        low, high = options.normalized_fiber_length_range
        term = terms["normalized_fiber_length_limits"]
        # at most one of the two hinges is active, so their sum squares to the same cost
        add("normalized_fiber_length_limits",
            ca.vec(_hinge(low - lm) + _hinge(lm - high)) / term.allowable_error
            / np.sqrt(lm.numel()))
    if terms["passive_muscle_force"].enabled:
        add("passive_muscle_force", _term(out["passive_forces"], terms["passive_muscle_force"]))
    group_terms = (("grouped_emg_scale", "emg_scale", options.activation_groups),
                   ("grouped_electromechanical_delay", "electromechanical_delay",
                    options.activation_groups))
    for term_name, v, groups in group_terms:
        devs = _group_deviation([values[v][i] for i in range(len(muscles))], groups, muscles)
        if terms[term_name].enabled and devs:
            add(term_name, ca.vertcat(*devs) / terms[term_name].allowable_error
                / np.sqrt(len(devs)))
    if terms["grouped_normalized_fiber_length"].enabled:
        cols = [lm[:, i] for i in range(len(muscles))]
        devs = _group_deviation(cols, options.fiber_length_groups, muscles)
        if devs:
            add("grouped_normalized_fiber_length", ca.vertcat(*devs)
                / terms["grouped_normalized_fiber_length"].allowable_error
                / np.sqrt(len(devs) * lm.shape[0]))
    syn_idx = [muscles.index(n) for n in options.synergy_muscles]
    if syn_idx and terms["extrapolated_muscle_activation"].enabled:
        add("extrapolated_muscle_activation",
            _term(ca.horzcat(*[out["activations"][:, i] for i in syn_idx]),
                  terms["extrapolated_muscle_activation"]))
    if out["residual_excitations"] and terms["residual_muscle_excitation"].enabled:
        add("residual_muscle_excitation",
            _term(ca.horzcat(*out["residual_excitations"].values()),
                  terms["residual_muscle_excitation"]))
    if syn_idx and terms["muscle_excitation_limit"].enabled:
        exc = ca.horzcat(*[out["excitations"][:, i] for i in syn_idx])
        add("muscle_excitation_limit", ca.vec(_hinge(exc - 1.0))
            / terms["muscle_excitation_limit"].allowable_error
            / np.sqrt(exc.numel()))
    neg_idx = sorted(set(syn_idx) | set(out["residual_excitations"]))
    if neg_idx and terms["negative_muscle_excitation"].enabled:
        exc = ca.horzcat(*[out["excitations"][:, i] for i in neg_idx])
        add("negative_muscle_excitation", ca.vec(_hinge(-exc))
            / terms["negative_muscle_excitation"].allowable_error
            / np.sqrt(exc.numel()))
    if not res:
        raise SettingsError("MTP: every cost term is disabled")
    r = ca.vertcat(*[e for _, e in res])
    term_names = list(dict.fromkeys(n for n, _ in res))
    breakdown = ca.Function("mtp_terms", [x], [ca.vertcat(*[
        ca.sumsqr(ca.vertcat(*[e for n, e in res if n == name])) for name in term_names])])
    if layout.n == 0:
        raise SettingsError("MTP: no design variable is switched on")
    fun = ca.Function("mtp_residual", [x], [r])
    jac = ca.Function("mtp_jacobian", [x], [ca.jacobian(r, x)])

    key = hashlib.sha1(json.dumps([layout.describe(), r.numel(), trial.name]).encode()).hexdigest()
    start, resumed = x0, False
    if checkpoint is not None:
        saved = checkpoint.load()
        if saved is not None and saved[1].get("key") == key:
            start = np.clip(saved[0]["x"], 0.0, 1.0)
            resumed = True
            if logger:
                logger.info("resuming from checkpoint %s", checkpoint.npz_path)
    bar = progress_bar(total=options.max_iterations, desc="MTP calibration",
                       disable=None if progress else True)
    count = {"n": 0, "best": np.inf, "residual_seconds": 0.0, "jacobian_seconds": 0.0,
             "jacobians": 0}
    every = checkpoint_interval(10)

    def residual(xv):
        t_eval = _time.perf_counter()
        value = np.asarray(fun(xv)).ravel()
        count["residual_seconds"] += _time.perf_counter() - t_eval
        count["n"] += 1
        bar.update(1)
        cost = float(value @ value)
        if cost < count["best"]:
            count["best"], count["x"] = cost, np.array(xv, float)
            bar.set_postfix(cost=f"{cost:.4g}")
        if checkpoint is not None and count["n"] % every == 0:
            checkpoint.save({"x": count["x"]}, {"key": key, "cost": count["best"],
                                                "evaluations": count["n"]})
        return value

    t0 = _time.perf_counter()
    try:
        solver = options.trust_region_solver
        if solver == "auto":
            solver = "exact" if r.numel() <= 1000 else "lsmr"
        jacobian = "2-point"
        if options.jacobian == "exact":
            as_matrix = np.asarray if solver == "exact" else _sparse

            def jacobian(xv):
                t_eval = _time.perf_counter()
                value = as_matrix(jac(xv))
                count["jacobian_seconds"] += _time.perf_counter() - t_eval
                count["jacobians"] += 1
                return value
        sol = least_squares(residual, start, jac=jacobian,
                            bounds=(0.0, 1.0), method="trf", max_nfev=options.max_iterations,
                            tr_solver=solver,
                            xtol=options.tolerance, ftol=options.tolerance,
                            gtol=options.tolerance)
    finally:
        bar.close()
    wall = _time.perf_counter() - t0
    if not np.all(np.isfinite(sol.fun)):
        raise SolverError(f"MTP: the calibration of trial '{trial.name}' ended with "
                          f"non-finite residuals ({sol.message})")
    if checkpoint is not None:
        if sol.status == 0:  # evaluation budget used up: keep the iterate to resume from
            checkpoint.save({"x": sol.x}, {"key": key, "cost": float(2 * sol.cost),
                                           "evaluations": count["n"]})
        else:
            checkpoint.clear()
    if logger:
        logger.info("MTP: %d evaluations, cost %.5g, %.1f s: %s", sol.nfev, 2 * sol.cost,
                    wall, sol.message)

    vf, wf = layout.values(sol.x)
    final = evaluate_model(trial, params, vf, emg_map, wf, commands, options.pennation)
    parameters = {v: vf[v] for v in VARIABLES}
    parameters["optimal_fiber_length"] = (params.optimal_fiber_length
                                          * vf["optimal_fiber_length_scale"])
    parameters["tendon_slack_length"] = (params.tendon_slack_length
                                         * vf["tendon_slack_length_scale"])
    parameters["max_isometric_force"] = params.max_isometric_force.copy()
    initial = {v: v0[v] for v in VARIABLES}
    initial["optimal_fiber_length"] = params.optimal_fiber_length.copy()
    initial["tendon_slack_length"] = params.tendon_slack_length.copy()
    initial["max_isometric_force"] = params.max_isometric_force.copy()
    at_bounds = []
    for j, (name, members) in enumerate(layout.describe()):
        if sol.x[j] <= 1e-4:
            at_bounds.append(f"{name} {'+'.join(members)}: lower")
        elif sol.x[j] >= 1 - 1e-4:
            at_bounds.append(f"{name} {'+'.join(members)}: upper")
    syn_weights = {kind: {muscles[i]: [float(w[k]) for k in sorted(w)] for i, w in ws.items()}
                   for kind, ws in wf.items()}
    passive_info = {}
    if passive_trials:
        sub = _passive_subset(passive_trials, muscles, coordinates)
        before = np.concatenate([(passive_moments(p, params, None, None, options.pennation)
                                  - p.joint_moments).ravel() for p in sub])
        after = np.concatenate([(passive_moments(p, params, parameters["optimal_fiber_length"],
                                                 parameters["tendon_slack_length"],
                                                 options.pennation)
                                 - p.joint_moments).ravel() for p in sub])
        passive_info = {"rmse_before": float(np.sqrt(np.mean(before ** 2))),
                        "rmse_after": float(np.sqrt(np.mean(after ** 2)))}
    settings = {"options": jsonable(dataclasses.asdict(options)),
                "resumed_from_checkpoint": resumed,
                "start_cost": float(np.sum(np.asarray(fun(start)) ** 2))}
    if vaf is not None:
        settings["synergy_vaf"] = float(vaf)
    # where the time went (s): building the CasADi residual and its exact Jacobian, the
    # solver (of which evaluating the residual and the Jacobian), the results after it
    settings["seconds"] = {"build": t0 - t_start, "solver": wall,
                           "residual_evaluations": count["residual_seconds"],
                           "jacobian_evaluations": count["jacobian_seconds"],
                           "jacobians": count["jacobians"]}
    result = MTPResult(
        muscles=list(muscles), coordinates=list(coordinates),
        emg_channels={n: emg_map.get(n, "synergy extrapolation") for n in muscles},
        time=trial.time.copy(), parameters=parameters, initial_parameters=initial,
        model_parameters=model_parameters, synergy_weights=syn_weights,
        activations=np.asarray(final["activations"]),
        excitations=np.asarray(final["excitations"]),
        normalized_fiber_lengths=np.asarray(final["normalized_fiber_lengths"]),
        model_moments=np.asarray(final["moments"]), joint_moments=trial.joint_moments.copy(),
        initial_model_moments=np.asarray(initial_out["moments"]),
        rmse=_rmse(final["moments"], trial.joint_moments, coordinates),
        initial_rmse=_rmse(initial_out["moments"], trial.joint_moments, coordinates),
        at_bounds=at_bounds, cost=float(2 * sol.cost), evaluations=int(sol.nfev),
        wall_time=wall, message=str(sol.message), settings=settings,
        cost_terms={n: float(c) for n, c in zip(term_names, np.asarray(breakdown(sol.x)).ravel())},
        length_initialization=jsonable(length_info), passive=passive_info)
    settings["seconds"]["results"] = _time.perf_counter() - t0 - wall
    return result


def _sparse(matrix):
    """A CasADi DM as a scipy.sparse CSC matrix (same sparsity)."""
    from scipy.sparse import csc_matrix

    sp = matrix.sparsity()
    colind, row = sp.get_ccs()
    return csc_matrix((np.asarray(matrix.nonzeros(), float), row, colind), shape=matrix.shape)


def _passive_subset(passive_trials, muscles, coordinates, step=1):
    """Passive trials restricted to ``muscles`` and ``coordinates`` (same order), every
    ``step``-th frame."""
    out = []
    for p in passive_trials:
        mi = [p.muscles.index(n) for n in muscles]
        ci = [p.coordinates.index(c) for c in coordinates]
        out.append(PassiveTrial(p.name, list(muscles), list(coordinates),
                                p.muscle_tendon_lengths[::step, mi],
                                p.moment_arms[::step][:, mi][:, :, ci],
                                p.joint_moments[::step, ci]))
    return out


calibrate = personalize  # old name
