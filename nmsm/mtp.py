"""Muscle-tendon personalization (MTP): EMG-driven calibration of a rigid-tendon Hill model.

The question: which EMG-to-activation parameters (electromechanical delay :math:`d`,
activation time constant :math:`\\tau_{act}`, activation shape factor :math:`c_3`, EMG
scale factor :math:`s`) and which Hill parameters (optimal fibre length
:math:`l^M_o`, tendon slack length :math:`l^T_s`) make the muscles, driven by the measured
EMG, reproduce the inverse-dynamics joint moments of a walking cycle? (Meyer et al. 2017;
dissertation chapter 2 and Appendix A.)

Model (per muscle :math:`m`, frame :math:`i`, :mod:`nmsm.muscle`)
    :math:`e_m(t) = s_m\\,\\mathrm{EMG}_m(t - d_m)`, neural activation from the discretized
    first-order dynamics (Appendix A eq. 4, :math:`\\tau_{deact} = 4 \\tau_{act}`),
    activation by eq. 7, tendon force
    :math:`F = F^M_o (a f_l(\\tilde l) f_v(\\tilde v) + f_p(\\tilde l)) \\cos\\alpha_o`,
    moments :math:`M_j = \\sum_m r_{mj} F_m`.

Synergy extrapolation
    A muscle without EMG (e.g. iliacus) gets :math:`\\mathrm{EMG}_m(t) = \\sum_k w_{mk}
    C_k(t)`, where :math:`C_k` are the synergy excitations of a non-negative matrix
    factorization of the measured EMG channels (:func:`nmsm.ncp.nmf`) and the weights
    :math:`w_{mk} \\ge 0` are extra design variables. Its EMG scale factor is fixed to 1
    (it would only rescale the weights). Optionally (``residual_excitations``, as the
    reference pipeline's synergy extrapolation does) every measured muscle also gets a
    residual excitation :math:`\\sum_k \\rho_{mk} C_k(t)` with small weights of either sign,
    penalized by its size.

Cost (a sum of squares of residual vectors, every term as in the reference pipeline)
    :math:`J = \\sum_{terms} \\frac{1}{n} \\sum ((v - v_c) / \\varepsilon)^2`
    with error centre :math:`v_c` and allowable error :math:`\\varepsilon` per term:
    joint-moment tracking against inverse dynamics, passive joint moments, deviations of
    each design variable from its centre, deviation of the normalized fibre length curves
    from their initial curves, passive muscle force, similarity inside muscle groups,
    normalized fibre length limits and (with synergy extrapolation) the magnitude of the
    extrapolated activations. Design variables are bounded (:data:`DEFAULT_BOUNDS`, those
    of the reference pipeline) and scaled to [0, 1]; the problem is solved by
    ``scipy.optimize.least_squares`` (trust region reflective; LSMR steps for large
    residual vectors, SVD steps for small ones) with the exact Jacobian from CasADi
    (the reference pipeline uses fmincon/SQP with finite differences).

Muscle-tendon length initialization (:func:`initialize_lengths`)
    Before the EMG-driven fit, optimal fibre and tendon slack lengths are scaled so that
    the passive force-length curves reproduce published passive joint moments and the
    normalized fibre lengths over the walking cycle stay in a physiological band
    (maximum between 1.0 and 1.2, minimum above 0.6).

Units: SI (s, m, N, N m, rad). Time-normalized cycles have 101 frames; the EMG file keeps a
margin of extra frames before and after the cycle for the delay and the activation
dynamics.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import time as _time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from . import muscle as _muscle
from .errors import DataError, ModelError, SettingsError, SolverError
from .io import pick_columns, read_table
from .muscle import MuscleParameters

#: the design variables, per muscle (or per group of muscles sharing them)
VARIABLES = (
    "electromechanical_delay",      # s
    "activation_time_constant",     # s
    "activation_shape_factor",      # dimensionless, 0 = linear
    "emg_scale",                    # dimensionless
    "optimal_fiber_length_scale",   # multiplies the model's optimal fibre length
    "tendon_slack_length_scale",    # multiplies the model's tendon slack length
)
#: EMG-to-activation variables (those a synergy-extrapolated muscle keeps, except the scale)
ACTIVATION_VARIABLES = VARIABLES[:4]

#: bounds of the reference pipeline (its delays are in 0.1 s and time constants in 0.01 s)
DEFAULT_BOUNDS = {
    "electromechanical_delay": (0.0, 0.125),
    "activation_time_constant": (0.0075, 0.035),
    "activation_shape_factor": (0.0, 0.35),
    "emg_scale": (0.05, 1.0),
    "optimal_fiber_length_scale": (0.6, 1.4),
    "tendon_slack_length_scale": (0.6, 1.4),
}
#: initial values of the reference pipeline
DEFAULT_INITIAL = {
    "electromechanical_delay": 0.05,
    "activation_time_constant": 0.015,
    "activation_shape_factor": 0.05,
    "emg_scale": 0.5,
    "optimal_fiber_length_scale": 1.0,
    "tendon_slack_length_scale": 1.0,
}


@dataclass
class CostTerm:
    """One cost term: residual (value - error_center) / allowable_error.

    ``error_center`` None means "the initial value" (deviation terms) or 0 (errors).
    """

    enabled: bool = True
    allowable_error: float = 1.0
    error_center: float | None = None


def default_cost_terms() -> dict:
    """The cost terms and allowable errors of the reference's MTP settings (SI units)."""
    return {
        # tracking
        "inverse_dynamics_joint_moment": CostTerm(True, 2.5),          # N m
        "passive_joint_moment": CostTerm(True, 2.0),                   # N m, passive trials
        # deviations of the design variables from their centres
        "electromechanical_delay": CostTerm(False, 0.05),              # s
        "activation_time_constant": CostTerm(True, 0.02, 0.015),       # s
        "activation_shape_factor": CostTerm(True, 0.1, 0.0),
        "emg_scale": CostTerm(True, 0.2, 0.3),
        "optimal_fiber_length_scale": CostTerm(True, 0.1, 1.0),
        "tendon_slack_length_scale": CostTerm(True, 0.1, 1.0),
        # normalized fibre length curves stay near their initial (length-initialized) curves
        "normalized_fiber_length": CostTerm(True, 0.05),
        # fibre lengths stay inside [min, max] (Appendix A: 0.3 < l~ < 1.3)
        "normalized_fiber_length_limits": CostTerm(True, 0.01),
        "passive_muscle_force": CostTerm(True, 50.0),                  # N
        # similarity inside muscle groups
        "grouped_normalized_fiber_length": CostTerm(True, 0.05),
        "grouped_emg_scale": CostTerm(True, 0.1),
        "grouped_electromechanical_delay": CostTerm(True, 0.02),       # s
        # synergy extrapolation
        "extrapolated_muscle_activation": CostTerm(True, 0.5),
        "muscle_excitation_limit": CostTerm(True, 0.05),               # excitation above 1
        # synergy-built (extrapolated or residual) excitations must not go below 0
        "negative_muscle_excitation": CostTerm(True, 0.0005),
        "residual_muscle_excitation": CostTerm(True, 0.05),            # synergy residuals
    }


@dataclass
class MTPOptions:
    """What to calibrate and how (every field has the reference pipeline's default).

    ``optimize``: variable -> bool (switch each design variable on or off);
    ``bounds``/``initial``: variable -> (lower, upper) / initial value, or a dict
    muscle -> value for per-muscle initial values; ``shared_groups``: group name ->
    muscles that share one value of every variable in ``shared_variables``;
    ``activation_groups`` / ``fiber_length_groups``: groups for the similarity terms;
    ``synergy_muscles``: muscles without EMG, extrapolated from ``n_synergies`` synergies.
    """

    optimize: dict = field(default_factory=lambda: {v: True for v in VARIABLES})
    bounds: dict = field(default_factory=lambda: dict(DEFAULT_BOUNDS))
    initial: dict = field(default_factory=lambda: dict(DEFAULT_INITIAL))
    shared_groups: dict = field(default_factory=dict)
    shared_variables: tuple = ACTIVATION_VARIABLES
    activation_groups: dict = field(default_factory=dict)
    fiber_length_groups: dict = field(default_factory=dict)
    synergy_muscles: list = field(default_factory=list)
    n_synergies: int = 3
    synergy_weight_bounds: tuple = (0.0, 1.0)
    residual_excitations: bool = False
    residual_weight_bounds: tuple = (-0.5, 0.5)
    cost_terms: dict = field(default_factory=default_cost_terms)
    normalized_fiber_length_range: tuple = (0.3, 1.3)
    max_iterations: int = 200
    tolerance: float = 1e-8
    pennation: str = "constant_angle"
    jacobian: str = "exact"  # "exact" (CasADi) or "2-point" (finite differences, for bench)
    # scipy least_squares tr_solver: "exact" (SVD of the Jacobian; precise, slow for many
    # residuals), "lsmr", or "auto" (exact up to 1000 residuals)
    trust_region_solver: str = "auto"
    passive_frame_step: int = 4  # passive-trial frames used in the calibration's passive term

    def __post_init__(self):
        for key in self.optimize:
            if key not in VARIABLES:
                raise SettingsError(f"MTP: unknown design variable '{key}' "
                                    f"(known: {', '.join(VARIABLES)})")
        self.optimize = {v: bool(self.optimize.get(v, True)) for v in VARIABLES}
        self.bounds = {v: tuple(self.bounds.get(v, DEFAULT_BOUNDS[v])) for v in VARIABLES}
        self.initial = {v: self.initial.get(v, DEFAULT_INITIAL[v]) for v in VARIABLES}
        if self.bounds["electromechanical_delay"][0] < 0:
            raise SettingsError("MTP: electromechanical delays must be >= 0 (lower bound "
                                f"{self.bounds['electromechanical_delay'][0]})")
        for v, (lo, hi) in self.bounds.items():
            if not lo < hi:
                raise SettingsError(f"MTP: bounds of '{v}' must satisfy lower < upper, got "
                                    f"({lo}, {hi})")
        terms = default_cost_terms()
        for key, term in self.cost_terms.items():
            if key not in terms:
                raise SettingsError(f"MTP: unknown cost term '{key}' "
                                    f"(known: {', '.join(terms)})")
            if isinstance(term, dict):
                term = CostTerm(**term)
            if term.allowable_error <= 0:
                raise SettingsError(f"MTP: cost term '{key}': allowable_error must be > 0")
            terms[key] = term
        self.cost_terms = terms
        if self.trust_region_solver not in ("auto", "exact", "lsmr"):
            raise SettingsError("MTP: trust_region_solver must be 'auto', 'exact' or 'lsmr', "
                                f"got {self.trust_region_solver!r}")
        if self.jacobian not in ("exact", "2-point"):
            raise SettingsError("MTP: jacobian must be 'exact' or '2-point', got "
                                f"{self.jacobian!r}")
        if self.n_synergies < 1:
            raise SettingsError(f"MTP: n_synergies must be >= 1, got {self.n_synergies}")


# ================================================================== data
@dataclass
class Trial:
    """One EMG-driven trial: cycle geometry and moments plus EMG with a time margin.

    ``time`` (n,) s, uniform; ``muscle_tendon_lengths``/``_velocities`` (n, m) m, m/s;
    ``moment_arms`` (n, m, c) m; ``joint_moments`` (n, c) N m (inverse dynamics);
    ``emg`` (n_emg, n_channels) on ``emg_time`` (s), which must cover ``time``.
    """

    name: str
    time: np.ndarray
    muscles: list
    coordinates: list
    muscle_tendon_lengths: np.ndarray
    muscle_tendon_velocities: np.ndarray
    moment_arms: np.ndarray
    joint_moments: np.ndarray
    emg_time: np.ndarray
    emg: np.ndarray
    emg_channels: list

    def __post_init__(self):
        n, m, c = len(self.time), len(self.muscles), len(self.coordinates)
        checks = {"muscle_tendon_lengths": (n, m), "muscle_tendon_velocities": (n, m),
                  "moment_arms": (n, m, c), "joint_moments": (n, c),
                  "emg": (len(self.emg_time), len(self.emg_channels))}
        for key, shape in checks.items():
            value = np.asarray(getattr(self, key), dtype=float)
            if value.shape != shape:
                raise DataError(f"trial '{self.name}': {key} has shape {value.shape}, "
                                f"expected {shape}")
            if not np.isfinite(value).all():
                idx = np.argwhere(~np.isfinite(value))[0]
                raise DataError(f"trial '{self.name}': {key} is not finite at {tuple(idx)}")
            setattr(self, key, value)
        self.time = np.asarray(self.time, float)
        self.emg_time = np.asarray(self.emg_time, float)
        steps = np.diff(self.time)
        if n < 3 or not np.allclose(steps, steps[0], rtol=1e-6, atol=1e-9):
            raise DataError(f"trial '{self.name}': the cycle time must be uniform (>= 3 frames)")
        if self.emg_time[0] > self.time[0] + 1e-9 or self.emg_time[-1] < self.time[-1] - 1e-9:
            raise DataError(f"trial '{self.name}': EMG ({self.emg_time[0]:.3f}-"
                            f"{self.emg_time[-1]:.3f} s) does not cover the cycle "
                            f"({self.time[0]:.3f}-{self.time[-1]:.3f} s)")

    @property
    def time_step(self) -> float:
        return float(self.time[1] - self.time[0])

    def padded_time(self) -> np.ndarray:
        """Uniform frames (cycle spacing) over the EMG time span; the cycle is a slice."""
        dt = self.time_step
        before = int(np.floor((self.time[0] - self.emg_time[0]) / dt + 1e-9))
        after = int(np.floor((self.emg_time[-1] - self.time[-1]) / dt + 1e-9))
        return self.time[0] + dt * np.arange(-before, len(self.time) + after)

    def cycle_slice(self) -> slice:
        dt = self.time_step
        before = int(np.floor((self.time[0] - self.emg_time[0]) / dt + 1e-9))
        return slice(before, before + len(self.time))


@dataclass
class PassiveTrial:
    """A passive trial: muscle-tendon lengths (n, m), moment arms (n, m, c), measured
    passive joint moments (n, c) N m of the relaxed limb moved through a range."""

    name: str
    muscles: list
    coordinates: list
    muscle_tendon_lengths: np.ndarray
    moment_arms: np.ndarray
    joint_moments: np.ndarray


def _on_time(df, time, path):
    """Rows of ``df`` at ``time`` (exact when the times agree, else linear interpolation)."""
    t = df.index.to_numpy(float)
    if len(t) == len(time) and np.allclose(t, time, atol=1e-6):
        return df
    if time[0] < t[0] - 1e-6 or time[-1] > t[-1] + 1e-6:
        raise DataError(f"covers {t[0]:.3f}-{t[-1]:.3f} s, the trial needs "
                        f"{time[0]:.3f}-{time[-1]:.3f} s", path=path)
    return pd.DataFrame({c: np.interp(time, t, df[c].to_numpy(float)) for c in df.columns},
                        index=time)


def _read_muscle_analysis(folder, prefix, muscles, coordinates, time=None):
    folder = Path(folder)
    length_path = folder / f"{prefix}_Length.sto"
    lengths = read_table(length_path)
    if time is None:
        time = lengths.index.to_numpy(float)
    out = {"lengths": pick_columns(_on_time(lengths, time, length_path), muscles, length_path)}
    velocity_path = folder / f"{prefix}_Velocity.sto"
    if velocity_path.is_file():
        v = read_table(velocity_path)
        out["velocities"] = pick_columns(_on_time(v, time, velocity_path), muscles, velocity_path)
    arms = []
    for coordinate in coordinates:
        arm_path = folder / f"{prefix}_MomentArm_{coordinate}.sto"
        df = read_table(arm_path)
        arms.append(pick_columns(_on_time(df, time, arm_path), muscles, arm_path))
    out["moment_arms"] = np.stack(arms, axis=2)
    out["time"] = np.asarray(time, float)
    return out


def load_trial(data_dir, trial, muscles, coordinates, emg_channels=None) -> Trial:
    """Read one trial from a preprocessed folder laid out as the reference pipeline's:
    ``IDData/<trial>.sto`` (columns ``<coordinate>_moment``), ``EMGData/<trial>.sto``,
    ``MAData/<trial>/<trial>_{Length,Velocity,MomentArm_<coordinate>}.sto``.
    """
    data_dir = Path(data_dir)
    id_path = data_dir / "IDData" / f"{trial}.sto"
    moments = read_table(id_path)
    time = moments.index.to_numpy(float)
    joint_moments = pick_columns(moments, coordinates, id_path, ("_moment", "_force", ""))
    ma = _read_muscle_analysis(data_dir / "MAData" / trial, trial, muscles, coordinates, time)
    if "velocities" not in ma:
        raise DataError("muscle-tendon velocities missing",
                        path=data_dir / "MAData" / trial / f"{trial}_Velocity.sto")
    emg_path = data_dir / "EMGData" / f"{trial}.sto"
    emg = read_table(emg_path)
    channels = list(emg.columns) if emg_channels is None else list(emg_channels)
    return Trial(trial, time, list(muscles), list(coordinates), ma["lengths"],
                 ma["velocities"], ma["moment_arms"], joint_moments,
                 emg.index.to_numpy(float), pick_columns(emg, channels, emg_path), channels)


def load_passive_trials(passive_dir, muscles, coordinates) -> list:
    """Passive trials from ``IDData/<name>.sto`` (moments, columns = coordinates) and
    ``MAData/<name>/<name>_MuscleAnalysis_{Length,MomentArm_<coordinate>}.sto``."""
    passive_dir = Path(passive_dir)
    names = sorted(p.stem for p in (passive_dir / "IDData").glob("*.sto"))
    if not names:
        raise DataError("no passive moment files (IDData/*.sto)", path=passive_dir)
    out = []
    for name in names:
        id_path = passive_dir / "IDData" / f"{name}.sto"
        moments = read_table(id_path)
        time = moments.index.to_numpy(float)
        ma = _read_muscle_analysis(passive_dir / "MAData" / name, f"{name}_MuscleAnalysis",
                                   muscles, coordinates, time)
        out.append(PassiveTrial(name, list(muscles), list(coordinates), ma["lengths"],
                                ma["moment_arms"],
                                pick_columns(moments, coordinates, id_path, ("", "_moment"))))
    return out


def read_osim_groups(model_path) -> dict:
    """Muscle groups (``ForceSet`` ``ObjectGroup``s) of an .osim file: name -> members."""
    path = Path(model_path)
    if not path.is_file():
        raise ModelError(f"{path}: model file not found")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ModelError(f"{path}: not a readable .osim (XML) file: {exc}") from None
    groups = {}
    for force_set in root.iter("ForceSet"):
        for group in force_set.iter("ObjectGroup"):
            members = group.findtext("members") or ""
            groups[group.get("name")] = members.split()
    return groups


def emg_channel_map(groups: dict, channels, muscles) -> dict:
    """muscle -> EMG channel, from groups named like the EMG channels (the reference
    pipeline's convention: group ``RecFem`` holds the muscles driven by channel RecFem)."""
    mapping = {}
    for channel in channels:
        if channel not in groups:
            raise ModelError(f"EMG channel '{channel}' has no muscle group of that name in "
                             "the model (needed to know which muscles it drives)")
        for name in groups[channel]:
            if name in muscles:
                if name in mapping and mapping[name] != channel:
                    raise ModelError(f"muscle '{name}' is driven by two EMG channels "
                                     f"('{mapping[name]}', '{channel}')")
                mapping[name] = channel
    return mapping


# ================================================================== synergy commands
def synergy_excitations(emg, n_synergies, seed=0):
    """Synergy excitations (frames x k, each scaled to a maximum of 1) of the measured
    EMG (frames x channels) by non-negative matrix factorization, and its VAF."""
    from .ncp import nmf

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


def _excitations(trial: Trial, emg_by_muscle, values, weights, commands, symbolic,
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


def _padded_emg(trial: Trial, emg_map: dict):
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


def evaluate_model(trial: Trial, params: MuscleParameters, values: dict, emg_map: dict,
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


def initialize_lengths(trial: Trial, passive_trials: list, params: MuscleParameters,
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


# ================================================================== calibration
@dataclass
class MTPResult:
    """Calibrated parameters and the model's outputs on the trial.

    ``parameters``: name -> per-muscle array (the six design variables, plus
    ``optimal_fiber_length``, ``tendon_slack_length``, ``max_isometric_force`` in SI);
    ``initial_parameters`` the same before calibration (after length initialization);
    ``model_parameters`` the .osim's Hill parameters; arrays over the cycle ``time``:
    ``activations``, ``excitations``, ``normalized_fiber_lengths`` (n, m),
    ``model_moments``, ``joint_moments`` (n, c) N m; ``rmse``: coordinate -> N m;
    ``at_bounds``: "variable muscle(s): lower|upper" for every design variable at a bound.
    """

    muscles: list
    coordinates: list
    emg_channels: dict
    time: np.ndarray
    parameters: dict
    initial_parameters: dict
    model_parameters: dict
    synergy_weights: dict
    activations: np.ndarray
    excitations: np.ndarray
    normalized_fiber_lengths: np.ndarray
    model_moments: np.ndarray
    joint_moments: np.ndarray
    initial_model_moments: np.ndarray
    rmse: dict
    initial_rmse: dict
    at_bounds: list
    cost: float
    evaluations: int
    wall_time: float
    message: str
    settings: dict = field(default_factory=dict)
    cost_terms: dict = field(default_factory=dict)
    length_initialization: dict = field(default_factory=dict)
    passive: dict = field(default_factory=dict)

    def muscle_parameters(self, model_parameters: MuscleParameters) -> MuscleParameters:
        """The personalized Hill parameters (for downstream phases)."""
        return dataclasses.replace(
            model_parameters.subset(self.muscles),
            optimal_fiber_length=np.asarray(self.parameters["optimal_fiber_length"], float),
            tendon_slack_length=np.asarray(self.parameters["tendon_slack_length"], float),
            max_isometric_force=np.asarray(self.parameters["max_isometric_force"], float),
        )

    # ---------------------------------------------------------------- files
    def save(self, folder, model_path=None, model_name=None) -> Path:
        """Write ``personalization.json``, ``activations.sto``, ``excitations.sto``,
        ``model_moments.sto``, ``normalized_fiber_lengths.sto`` and, given the input
        ``model_path``, the personalized model ``<name>_mtp.osim``."""
        from .io import write_storage
        from .runtime import write_json

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        frames = {
            "activations.sto": (self.activations, self.muscles),
            "excitations.sto": (self.excitations, self.muscles),
            "normalized_fiber_lengths.sto": (self.normalized_fiber_lengths, self.muscles),
            "model_moments.sto": (self.model_moments, self.coordinates),
            "inverse_dynamics_moments.sto": (self.joint_moments, self.coordinates),
        }
        for name, (values, columns) in frames.items():
            df = pd.DataFrame(np.asarray(values), index=pd.Index(self.time, name="time"),
                              columns=list(columns))
            write_storage(folder / name, df)
        data = {k: _jsonable(getattr(self, k)) for k in (
            "muscles", "coordinates", "emg_channels", "parameters", "initial_parameters",
            "model_parameters", "synergy_weights", "rmse", "initial_rmse", "at_bounds",
            "cost", "evaluations", "wall_time", "message", "settings", "cost_terms",
            "length_initialization", "passive")}
        data["initial_model_moments"] = np.asarray(self.initial_model_moments).tolist()
        data["units"] = {"electromechanical_delay": "s", "activation_time_constant": "s",
                         "optimal_fiber_length": "m", "tendon_slack_length": "m",
                         "max_isometric_force": "N", "rmse": "N m"}
        if model_path is not None:
            model_path = Path(model_path)
            name = model_name or f"{model_path.stem}_mtp.osim"
            out = folder / name
            write_personalized_model(model_path, out, self.muscles, self.parameters)
            data["personalized_model"] = name
        write_json(folder / "personalization.json", data)
        return folder

    @classmethod
    def load(cls, folder) -> "MTPResult":
        from .io import read_storage

        folder = Path(folder)
        path = folder / "personalization.json"
        if not path.is_file():
            raise DataError("no MTP result here (personalization.json missing)", path=folder)
        data = json.loads(path.read_text())
        frames = {k: read_storage(folder / f"{k}.sto") for k in (
            "activations", "excitations", "normalized_fiber_lengths", "model_moments",
            "inverse_dynamics_moments")}
        arr = lambda d: {k: np.asarray(v, float) for k, v in d.items()}  # noqa: E731
        return cls(
            muscles=data["muscles"], coordinates=data["coordinates"],
            emg_channels=data["emg_channels"],
            time=frames["model_moments"].index.to_numpy(float),
            parameters=arr(data["parameters"]),
            initial_parameters=arr(data["initial_parameters"]),
            model_parameters=arr(data["model_parameters"]),
            synergy_weights=data["synergy_weights"],
            activations=frames["activations"][data["muscles"]].to_numpy(float),
            excitations=frames["excitations"][data["muscles"]].to_numpy(float),
            normalized_fiber_lengths=frames["normalized_fiber_lengths"][
                data["muscles"]].to_numpy(float),
            model_moments=frames["model_moments"][data["coordinates"]].to_numpy(float),
            joint_moments=frames["inverse_dynamics_moments"][data["coordinates"]].to_numpy(float),
            initial_model_moments=np.asarray(data["initial_model_moments"], float),
            rmse=data["rmse"], initial_rmse=data["initial_rmse"], at_bounds=data["at_bounds"],
            cost=data["cost"], evaluations=data["evaluations"], wall_time=data["wall_time"],
            message=data["message"], settings=data["settings"],
            cost_terms=data.get("cost_terms", {}),
            length_initialization=data.get("length_initialization", {}),
            passive=data.get("passive", {}),
        )


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def write_personalized_model(model_path, out_path, muscles, parameters) -> Path:
    """Copy of ``model_path`` with the muscles' optimal fibre lengths, tendon slack lengths
    and maximum isometric forces replaced (OpenSim writes it; the copy is reloaded to check)."""
    from .opensim_bridge import call

    values = {name: {k: float(parameters[k][i]) for k in (
        "optimal_fiber_length", "tendon_slack_length", "max_isometric_force")}
        for i, name in enumerate(muscles)}
    call("nmsm._opensim_mtp:write_muscle_parameters", str(Path(model_path).resolve()),
         str(Path(out_path).resolve()), values)
    return Path(out_path)


def _rmse(model, data, coordinates):
    err = np.sqrt(np.mean((np.asarray(model) - np.asarray(data)) ** 2, axis=0))
    return {c: float(e) for c, e in zip(coordinates, err)}


def calibrate(trial: Trial, params: MuscleParameters, emg_map: dict,
              options: MTPOptions | None = None, passive_trials=None,
              length_initialization: LengthInitialization | None = None,
              checkpoint=None, progress=True, logger=None) -> MTPResult:
    """Calibrate the EMG-driven model of ``trial`` (see the module docstring).

    ``params``: Hill parameters of ``trial.muscles`` (e.g. ``MuscleParameters.from_osim``);
    ``emg_map``: muscle -> EMG channel (muscles missing from it must be listed in
    ``options.synergy_muscles``); ``passive_trials`` for the passive-moment term;
    ``length_initialization``: its scale factors become the new reference lengths (the
    calibrated scale factors multiply them); ``checkpoint``: a
    :class:`nmsm.runtime.Checkpoint` to resume from and to save the iterate to.
    """
    from scipy.optimize import least_squares

    from .runtime import progress as progress_bar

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
    count = {"n": 0, "best": np.inf}

    def residual(xv):
        value = np.asarray(fun(xv)).ravel()
        count["n"] += 1
        bar.update(1)
        cost = float(value @ value)
        if cost < count["best"]:
            count["best"], count["x"] = cost, np.array(xv, float)
            bar.set_postfix(cost=f"{cost:.4g}")
        if checkpoint is not None and count["n"] % 10 == 0:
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
            jacobian = (lambda xv: np.asarray(jac(xv))) if solver == "exact" \
                else (lambda xv: _sparse(jac(xv)))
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
    settings = {"options": _jsonable(dataclasses.asdict(options)),
                "resumed_from_checkpoint": resumed,
                "start_cost": float(np.sum(np.asarray(fun(start)) ** 2))}
    if vaf is not None:
        settings["synergy_vaf"] = float(vaf)
    return MTPResult(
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
        length_initialization=_jsonable(length_info), passive=passive_info)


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


# ================================================================== geometry from a surrogate
def geometry_from_surrogate(surrogate, kinematics: pd.DataFrame, muscles, coordinates):
    """Muscle-tendon lengths (n, m), velocities (n, m) and moment arms (n, m, c) from a
    :class:`nmsm.surrogate.MuscleSurrogate` at the poses of ``kinematics`` (DataFrame
    indexed by time, radians; velocities by differentiating the coordinates in time)."""
    missing = [c for c in surrogate.coordinate_names if c not in kinematics.columns]
    if missing:
        raise DataError(f"kinematics lack the surrogate coordinates {missing}")
    for c in coordinates:
        if c not in surrogate.coordinate_names:
            raise ModelError(f"coordinate '{c}' is not a surrogate coordinate "
                             f"({', '.join(surrogate.coordinate_names)})")
    unknown = [m for m in muscles if m not in surrogate.muscle_names]
    if unknown:
        raise ModelError(f"the surrogate has no muscle(s) {', '.join(unknown)}")
    q = kinematics[surrogate.coordinate_names].to_numpy(float)
    t = kinematics.index.to_numpy(float)
    qdot = np.gradient(q, t, axis=0, edge_order=2)
    lengths, arms, velocities = surrogate.geometry(q, qdot)
    mi = [surrogate.muscle_names.index(m) for m in muscles]
    ci = [surrogate.coordinate_names.index(c) for c in coordinates]
    return lengths[:, mi], velocities[:, mi], arms[:, mi][:, :, ci]


def trial_with_surrogate(trial: Trial, surrogate, kinematics: pd.DataFrame) -> Trial:
    """A copy of ``trial`` whose geometry comes from ``surrogate`` at ``kinematics``
    (interpolated onto the trial's frames)."""
    kin = _on_time(kinematics, trial.time, "kinematics")
    lengths, velocities, arms = geometry_from_surrogate(surrogate, kin, trial.muscles,
                                                        trial.coordinates)
    return dataclasses.replace(trial, muscle_tendon_lengths=lengths,
                               muscle_tendon_velocities=velocities, moment_arms=arms)


# ================================================================== settings file / CLI
SETTINGS_TEMPLATE = """
# nmsm mtp: EMG-driven muscle-tendon personalization (calibration of an EMG-driven model)
# Paths are relative to this settings file.

# OpenSim model (.osim) whose muscles are personalized; its ForceSet groups named like the
# EMG channels say which muscles each channel drives (the reference pipeline's convention)
model_file = ""
# preprocessed data: IDData/<trial>.sto, EMGData/<trial>.sto (with a delay margin),
# MAData/<trial>/<trial>_{Length,Velocity,MomentArm_<coordinate>}.sto
data_directory = ""
trial = "gait_1"
# optional surrogate.json (nmsm surrogate): geometry from IKData/<trial>.sto through it
# instead of MAData
surrogate_file = ""
# optional passive trials: IDData/<name>.sto and MAData/<name>/<name>_MuscleAnalysis_*.sto
passive_data_directory = ""
# folder for the personalized model, personalization.json, .sto files and log.txt
results_directory = "mtp_results"

# joint moments tracked (inverse dynamics columns <coordinate>_moment)
coordinates = ["hip_flexion_r", "knee_angle_r", "ankle_angle_r"]
# EMG channels used (each names a model group of muscles)
emg_channels = []
# model groups of muscles without EMG: synergy extrapolation (empty = none)
missing_emg_groups = []
n_synergies = 3
# add synergy-based residual excitations to the measured muscles (reference pipeline)
residual_excitations = true
# model groups for the similarity terms (grouped EMG scale/delay; grouped fibre lengths)
activation_groups = []
fiber_length_groups = []
# model groups whose muscles share one value of every EMG-to-activation variable
shared_groups = []

# muscle-tendon length initialization from the passive trials before the calibration
initialize_lengths = true
# optimizer: scipy least_squares (trust region reflective) with CasADi's exact Jacobian
max_iterations = 200
tolerance = 1e-8

# design variables switched on or off
[optimize]
electromechanical_delay = true
activation_time_constant = true
activation_shape_factor = true
emg_scale = true
optimal_fiber_length_scale = true
tendon_slack_length_scale = true

# bounds [lower, upper] (s for the delay and time constant)
[bounds]
electromechanical_delay = [0.0, 0.125]
activation_time_constant = [0.0075, 0.035]
activation_shape_factor = [0.0, 0.35]
emg_scale = [0.05, 1.0]
optimal_fiber_length_scale = [0.6, 1.4]
tendon_slack_length_scale = [0.6, 1.4]

# initial values
[initial]
electromechanical_delay = 0.05
activation_time_constant = 0.015
activation_shape_factor = 0.05
emg_scale = 0.5
optimal_fiber_length_scale = 1.0
tendon_slack_length_scale = 1.0

# cost terms overriding the defaults, e.g.
#   inverse_dynamics_joint_moment = {enabled = true, allowable_error = 2.5}
#   emg_scale = {enabled = true, allowable_error = 0.2, error_center = 0.3}
# terms (default allowable error): inverse_dynamics_joint_moment (2.5 N m),
# passive_joint_moment (2 N m), electromechanical_delay (off, 0.05 s),
# activation_time_constant (0.02 s around 0.015), activation_shape_factor (0.1 around 0),
# emg_scale (0.2 around 0.3), optimal_fiber_length_scale (0.1 around 1),
# tendon_slack_length_scale (0.1 around 1), normalized_fiber_length (0.05, change of the
# curves), normalized_fiber_length_limits (0.01, outside 0.3-1.3), passive_muscle_force
# (50 N), grouped_normalized_fiber_length (0.05), grouped_emg_scale (0.1),
# grouped_electromechanical_delay (0.02 s), extrapolated_muscle_activation (0.5),
# residual_muscle_excitation (0.05), muscle_excitation_limit (0.05 above 1),
# negative_muscle_excitation (0.0005 below 0, synergy-built excitations)
[cost_terms]
"""


def _groups_from(model_groups, names, src, key):
    out = {}
    for name in names:
        if name not in model_groups:
            raise SettingsError(f"{src}: {key}: the model has no group '{name}' "
                                f"(groups: {', '.join(sorted(model_groups))})")
        out[name] = list(model_groups[name])
    return out


def run_settings(settings: dict, settings_path=None) -> MTPResult:
    """Run the 'mtp' phase from a settings dict (see :data:`SETTINGS_TEMPLATE`)."""
    from .runtime import Checkpoint, phase_logger
    from .settings import resolve_path

    src = settings.get("_settings_path", str(settings_path or "settings"))
    model_path = resolve_path(settings, "model_file")
    data_dir = resolve_path(settings, "data_directory")
    results = resolve_path(settings, "results_directory", must_exist=False)
    results.mkdir(parents=True, exist_ok=True)
    log = phase_logger("mtp", results)
    coordinates = list(settings["coordinates"])
    if not coordinates:
        raise SettingsError(f"{src}: 'coordinates' is empty")
    channels = list(settings["emg_channels"])
    if not channels:
        raise SettingsError(f"{src}: 'emg_channels' is empty")
    groups = read_osim_groups(model_path)
    missing_groups = _groups_from(groups, settings["missing_emg_groups"], src,
                                  "missing_emg_groups")
    synergy_muscles = list(dict.fromkeys(m for g in missing_groups.values() for m in g))
    params_all = MuscleParameters.from_osim(model_path)
    model_muscles = params_all.names
    emg_map = emg_channel_map(groups, channels, model_muscles)
    muscles = [m for m in model_muscles if m in emg_map or m in synergy_muscles]
    if not muscles:
        raise SettingsError(f"{src}: no muscle is driven by the EMG channels listed")
    trial = load_trial(data_dir, settings["trial"], muscles, coordinates) \
        if not settings["surrogate_file"] else None
    if settings["surrogate_file"]:
        from .io import read_storage
        from .surrogate import MuscleSurrogate

        surrogate = MuscleSurrogate.load(resolve_path(settings, "surrogate_file"))
        kin = read_storage(data_dir / "IKData" / f"{settings['trial']}.sto",
                           model=str(model_path), to_radians=True)
        trial = _trial_from_files_and_surrogate(data_dir, settings["trial"], muscles,
                                                coordinates, surrogate, kin)
    passive = None
    if settings["passive_data_directory"]:
        passive = load_passive_trials(resolve_path(settings, "passive_data_directory"),
                                      muscles, coordinates)
    params = params_all.subset(muscles)
    lengths = None
    if settings["initialize_lengths"]:
        if not passive:
            raise SettingsError(f"{src}: initialize_lengths needs passive_data_directory")
        lengths = initialize_lengths(trial, passive, params)
        log.info("length initialization: passive moment RMSE %.2f -> %.2f N m",
                 lengths.passive_rmse_before, lengths.passive_rmse_after)
    options = MTPOptions(
        optimize=dict(settings["optimize"]),
        bounds={k: tuple(v) for k, v in settings["bounds"].items()},
        initial=dict(settings["initial"]),
        shared_groups=_groups_from(groups, settings["shared_groups"], src, "shared_groups"),
        activation_groups=_groups_from(groups, settings["activation_groups"], src,
                                       "activation_groups"),
        fiber_length_groups=_groups_from(groups, settings["fiber_length_groups"], src,
                                         "fiber_length_groups"),
        synergy_muscles=synergy_muscles, n_synergies=int(settings["n_synergies"]),
        residual_excitations=bool(settings["residual_excitations"]) and bool(synergy_muscles),
        cost_terms={k: CostTerm(**v) for k, v in settings["cost_terms"].items()},
        max_iterations=int(settings["max_iterations"]), tolerance=float(settings["tolerance"]),
    )
    log.info("calibrating %d muscles (%s) on %s", len(muscles), ", ".join(muscles),
             ", ".join(coordinates))
    result = calibrate(trial, params, emg_map, options, passive, lengths,
                       checkpoint=Checkpoint(results, "mtp_checkpoint"), logger=log)
    result.settings["settings_file"] = src
    result.save(results, model_path)
    log.info("joint-moment RMSE: %s", ", ".join(f"{c} {v:.2f} N m" for c, v in result.rmse.items()))
    if result.at_bounds:
        log.info("at bounds: %s", "; ".join(result.at_bounds))
    log.info("wrote %s", results)
    return result


def _trial_from_files_and_surrogate(data_dir, trial_name, muscles, coordinates, surrogate,
                                    kinematics):
    """Trial with ID moments and EMG from files and geometry from the surrogate."""
    data_dir = Path(data_dir)
    id_path = data_dir / "IDData" / f"{trial_name}.sto"
    moments = read_table(id_path)
    time = moments.index.to_numpy(float)
    joint_moments = pick_columns(moments, coordinates, id_path, ("_moment", "_force", ""))
    kin = _on_time(kinematics, time, data_dir / "IKData" / f"{trial_name}.sto")
    lengths, velocities, arms = geometry_from_surrogate(surrogate, kin, muscles, coordinates)
    emg_path = data_dir / "EMGData" / f"{trial_name}.sto"
    emg = read_table(emg_path)
    return Trial(trial_name, time, list(muscles), list(coordinates), lengths, velocities,
                 arms, joint_moments, emg.index.to_numpy(float),
                 emg.to_numpy(float), list(emg.columns))


# ================================================================== reference pipeline settings
def read_reference_settings(path) -> dict:
    """The parts of an NMSM Pipeline ``MuscleTendonPersonalizationTool`` settings file
    (.xml) that define the problem: coordinates, EMG channel groups, groups without EMG,
    activation and fibre-length groups, synergy extrapolation (enabled, count)."""
    path = Path(path)
    if not path.is_file():
        raise SettingsError(f"{path}: settings file not found")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise SettingsError(f"{path}: not readable XML: {exc}") from None
    tool = root.find("MuscleTendonPersonalizationTool")
    if tool is None:
        raise SettingsError(f"{path}: no MuscleTendonPersonalizationTool element")

    def words(tag):
        return (tool.findtext(tag) or "").split()

    synergy = tool.find("MTPSynergyExtrapolation")
    enabled = synergy is not None and (synergy.findtext("is_enabled") or "").strip() == "true"
    return {
        "coordinates": words("coordinate_list"),
        "emg_channels": words("collected_emg_channel_muscle_groups"),
        "missing_emg_groups": words("missing_emg_channel_muscle_groups"),
        "activation_groups": words("activation_muscle_groups"),
        "fiber_length_groups": words("normalized_fiber_length_muscle_groups"),
        "synergy_extrapolation": enabled,
        "n_synergies": (int(synergy.findtext("number_of_synergies") or 3)
                        if synergy is not None else 0),
        "results_directory": (tool.findtext("results_directory") or "").strip(),
    }


@dataclass
class Setup:
    """Everything :func:`calibrate` needs, gathered from a model and data folders."""

    trial: Trial
    params: MuscleParameters
    emg_map: dict
    options: MTPOptions
    passive_trials: list
    groups: dict


def setup_from_reference(settings_xml, model_path, data_dir, passive_dir=None,
                         trial_name="gait_1", residual_excitations=True) -> Setup:
    """Build the calibration problem the reference pipeline's settings file describes
    (its groups, channels, coordinates and synergy extrapolation) on our data folders; the
    cost terms are nmsm's defaults (:func:`default_cost_terms`)."""
    ref = read_reference_settings(settings_xml)
    groups = read_osim_groups(model_path)
    missing = _groups_from(groups, ref["missing_emg_groups"] if ref["synergy_extrapolation"]
                           else [], str(settings_xml), "missing_emg_channel_muscle_groups")
    synergy_muscles = list(dict.fromkeys(m for g in missing.values() for m in g))
    params_all = MuscleParameters.from_osim(model_path)
    emg_map = emg_channel_map(groups, ref["emg_channels"], params_all.names)
    muscles = [m for m in params_all.names if m in emg_map or m in synergy_muscles]
    trial = load_trial(data_dir, trial_name, muscles, ref["coordinates"])
    passive = load_passive_trials(passive_dir, muscles, ref["coordinates"]) if passive_dir else []
    options = MTPOptions(
        activation_groups=_groups_from(groups, ref["activation_groups"], str(settings_xml),
                                       "activation_muscle_groups"),
        fiber_length_groups=_groups_from(groups, ref["fiber_length_groups"], str(settings_xml),
                                         "normalized_fiber_length_muscle_groups"),
        synergy_muscles=synergy_muscles, n_synergies=max(ref["n_synergies"], 1),
        residual_excitations=residual_excitations and bool(synergy_muscles))
    return Setup(trial, params_all.subset(muscles), emg_map, options, passive, groups)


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


def check_channel_map(channel_muscles: dict, emg_channels, muscles, synergy_muscles=(),
                      source="EMG channel map") -> dict:
    """Validate a channel -> muscles mapping against the EMG file's channels and the
    model's muscles and return it as muscle -> channel. Raises DataError for a channel
    not in the EMG data, ModelError for an unknown muscle, a muscle driven by two channels
    or a mapped muscle that is also extrapolated from synergies."""
    emg_channels, muscles = list(emg_channels), set(muscles)
    synergy_muscles = set(synergy_muscles)
    mapping = {}
    for channel, names in channel_muscles.items():
        if channel not in emg_channels:
            raise DataError(f"{source}: channel '{channel}' is not in the EMG data "
                            f"(channels: {', '.join(emg_channels)})")
        for name in names:
            if name not in muscles:
                raise ModelError(f"{source}: channel '{channel}' drives '{name}', which is "
                                 "not a muscle of the model")
            if name in mapping:
                raise ModelError(f"{source}: muscle '{name}' is driven by two EMG channels "
                                 f"('{mapping[name]}', '{channel}')")
            if name in synergy_muscles:
                raise ModelError(f"{source}: muscle '{name}' has EMG channel '{channel}' "
                                 "but is also extrapolated from synergies")
            mapping[name] = channel
    return mapping


def whole_leg_setup(model_path, data_dir, surrogate, kinematics=None, trial_name="gait_1",
                    channel_muscles=None, missing_groups=WHOLE_LEG_MISSING_GROUPS,
                    n_synergies=5, residual_excitations=True, max_iterations=150) -> Setup:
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
    from .io import read_storage

    model_path, data_dir = Path(model_path), Path(data_dir)
    groups = read_osim_groups(model_path)
    if "right_leg" not in groups:
        raise ModelError(f"{model_path}: no 'right_leg' muscle group")
    muscles = list(groups["right_leg"])
    synergy_muscles = list(dict.fromkeys(
        m for g in _groups_from(groups, missing_groups, str(model_path),
                                "missing_groups").values() for m in g))
    emg_path = data_dir / "EMGData" / f"{trial_name}.sto"
    emg_channels = list(read_table(emg_path).columns)
    emg_map = check_channel_map(WHOLE_LEG_CHANNEL_MUSCLES if channel_muscles is None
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
    trial = _trial_from_files_and_surrogate(data_dir, trial_name, muscles,
                                            list(WHOLE_LEG_COORDINATES), surrogate, kinematics)
    options = MTPOptions(
        synergy_muscles=synergy_muscles, n_synergies=n_synergies,
        residual_excitations=residual_excitations, max_iterations=max_iterations,
        activation_groups={k: v for k, v in groups.items() if k.endswith("ActivationGroupR")},
        fiber_length_groups={k: v for k, v in groups.items()
                             if k.endswith("NormalizedFiberLengthGroupR")})
    return Setup(trial, MuscleParameters.from_osim(model_path, muscles), emg_map, options, [],
                 groups)


def read_reference_results(folder) -> dict:
    """Results of the reference pipeline's MTP (a ``MTPResults*`` folder): parameters in
    SI units (from its ``.osimx`` and ``muscleModelParameters.sto``), and DataFrames of its
    model moments (with synergy extrapolation when present), inverse-dynamics moments,
    activations and normalized fibre lengths. For side-by-side comparison only."""
    folder = Path(folder)
    osimx = sorted(folder.glob("*.osimx"))
    if not osimx:
        raise DataError("no .osimx file (reference MTP results expected)", path=folder)
    root = ET.parse(osimx[0]).getroot()
    keys = {"electromechanical_delay": "electromechanical_delay",
            "activation_time_constant": "activation_time_constant",
            "activation_nonlinearity_constant": "activation_shape_factor",
            "emg_scale_factor": "emg_scale", "optimal_fiber_length": "optimal_fiber_length",
            "tendon_slack_length": "tendon_slack_length",
            "max_isometric_force": "max_isometric_force"}
    # the reference stores delays in 0.1 s and time constants in 0.01 s
    units = {"electromechanical_delay": 0.1, "activation_time_constant": 0.01}
    names, values = [], {v: [] for v in keys.values()}
    for m in root.iter("RCNLMuscle"):
        names.append(m.get("name"))
        for tag, key in keys.items():
            text = m.findtext(tag)
            values[key].append(np.nan if text is None else float(text) * units.get(key, 1.0))
    analysis = folder / "Analysis"

    def table(kind):
        path = analysis / kind / f"gait_1_{kind}.sto"
        return read_table(path) if path.is_file() else None

    moments = table("modelJointMomentsSynx")
    if moments is None:
        moments = table("modelJointMoments")
    activations = table("muscleActivationsSynx")
    if activations is None:
        activations = table("muscleActivations")
    return {"muscles": names, "parameters": {k: np.array(v) for k, v in values.items()},
            "model_moments": moments,
            "inverse_dynamics_moments": table("inverseDynamicsJointMoments"),
            "activations": activations,
            "normalized_fiber_lengths": table("normalizedFiberLengths")}
