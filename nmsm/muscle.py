"""EMG-driven rigid-tendon Hill muscle model (NumPy and CasADi).

Every function accepts NumPy arrays *or* CasADi ``SX``/``MX``/``DM`` expressions and
uses the matching operations, so the same code evaluates data and builds exact
derivatives for IPOPT. Array conventions: per-frame quantities are ``(n_frames,
n_muscles)``; per-muscle parameters are ``(n_muscles,)`` (CasADi: a row ``(1, n)`` or a
column ``(n, 1)``, broadcast over frames). Units: SI (m, m/s, N, s, rad).

Curves
------
The active force-length, passive force-length and force-velocity curves are those of
OpenSim 4.6's ``MeyerFregly2016Muscle`` (the rigid-tendon muscle of the NMSM Pipeline),
checked against OpenSim in ``tests/test_muscle.py`` to 1e-12:

- active: sum of three Gaussian-like terms
  :math:`b_1 \\exp(-\\tfrac12 (\\tilde l - b_2)^2 / (b_3 + b_4 \\tilde l)^2)`,
- passive: :math:`e_1 \\ln(1 + \\exp(e_2 (\\tilde l - e_3)))`,
- force-velocity: :math:`d_1 + d_2 \\arctan(d_3 + d_4 \\arctan(d_5 + d_6 \\tilde v))`.

Pennation
---------
Two conventions, chosen with ``pennation=``:

- ``"constant_angle"`` (default; the reference pipeline, Meyer et al. 2017, eqs. 2-3 of
  the dissertation's Appendix A): the pennation angle stays at its value at optimal
  fibre length, :math:`\\tilde l^M = (l^{MT} - l^T_s) / (l^M_o \\cos\\alpha_o)`,
  :math:`\\tilde v^M = v^{MT} / (v_{max} l^M_o \\cos\\alpha_o)`, tendon force
  :math:`F^M_o (a f_l f_v + f_p) \\cos\\alpha_o`.
- ``"constant_width"`` (OpenSim's ``MeyerFregly2016Muscle``): the fibre keeps the width
  :math:`w = l^M_o \\sin\\alpha_o`, so :math:`l^M = \\sqrt{(l^{MT} - l^T_s)^2 + w^2}`,
  :math:`\\cos\\alpha = (l^{MT} - l^T_s) / l^M`, :math:`v^M = v^{MT} \\cos\\alpha`.

Both agree exactly when :math:`\\alpha_o = 0`; with pennation they differ by a few per
cent in normalized fibre length (tests quantify it).

Elastic tendon
--------------
:func:`elastic_tendon_states` gives the fibre states of the same muscles with a compliant
tendon (De Groote-Fregly 2016 tendon curve, :func:`tendon_force_length`) for given
activation and muscle-tendon length histories, by integrating the tendon-fibre force
equilibrium implicitly; :func:`elastic_tendon_equilibrium` is its static equilibrium and
:func:`elastic_tendon_fiber_velocity` the explicit ODE's fibre velocity. The
DeGrooteFregly2016Muscle curves (``curves="degroote_fregly"``) let the tests compare them
with OpenSim's elastic-tendon muscle. The integrator is NumPy only; the tendon curve
:func:`tendon_force_length` and its inverse :func:`tendon_length_from_force` also accept
CasADi expressions (used by :func:`nmsm.static_optimization.elastic_static_optimization`).

Activation
----------
EMG to activation follows the dissertation's Appendix A: excitation
:math:`e(t) = s \\cdot \\mathrm{EMG}(t - d)` (electromechanical delay :math:`d`, EMG scale
factor :math:`s`), neural activation from the first-order dynamics
:math:`\\dot u = (c_1 e + c_2)(e - u)`, :math:`c_1 = 1/\\tau_{act} - 1/\\tau_{deact}`,
:math:`c_2 = 1/\\tau_{deact}`, :math:`\\tau_{deact} = 4 \\tau_{act}`, discretized with the
second-order backward difference of eq. (4), then the nonlinear activation of eq. (7)
with shape factor :math:`c_3 \\in [0, 0.35]` (0 = linear).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .errors import DataError, ModelError

# --- MeyerFregly2016Muscle curve constants (OpenSim 4.6; identical to the NMSM Pipeline) ---
_ACTIVE = (
    (0.8174335195120225, 1.054348561163096, 0.16194288662761705, 0.06381565266097716),
    (0.43130780147182907, 0.7163004817144202, -0.029060905806803296, 0.19835014521987723),
    (0.1, 1.0, 0.353553390593274, 0.0),
)
_PASSIVE = (0.232000797810576, 12.438535493526128, 1.329470475731338)
_FORCE_VELOCITY = (
    -32.51401019139919, 22.160392466960214, 18.7932134796918,
    6.320952269683997, -0.27671677680513945, 8.053304562566995,
)
# nonlinear activation constants g1..g5 (dissertation Appendix A, eq. 7)
_NONLINEAR = (-7.623, 29.280, 0.884, 17.227, 4.108)

PENNATION_MODELS = ("constant_angle", "constant_width")


# ------------------------------------------------------------------ numpy / casadi dispatch
def is_casadi(*values) -> bool:
    """True if any value is a CasADi SX/MX/DM (casadi itself is imported only then)."""
    return any(type(v).__module__.split(".")[0] == "casadi" for v in values)


def _ca():
    import casadi

    return casadi


def _exp(x):
    return _ca().exp(x) if is_casadi(x) else np.exp(x)


def _atan(x):
    return _ca().atan(x) if is_casadi(x) else np.arctan(x)


def _sqrt(x):
    return _ca().sqrt(x) if is_casadi(x) else np.sqrt(x)


def _cos(x):
    return _ca().cos(x) if is_casadi(x) else np.cos(x)


def _sin(x):
    return _ca().sin(x) if is_casadi(x) else np.sin(x)


def _asarray(x):
    return x if is_casadi(x) else np.asarray(x, dtype=float)


def _per_muscle(p, like):
    """Broadcast a per-muscle vector ``p`` against frame data ``like`` (numpy or CasADi).

    NumPy: returned as is (broadcasting does the rest). CasADi: a (1, m) row repeated over
    the rows of ``like`` (CasADi only broadcasts scalars).
    """
    if not is_casadi(p, like):
        return np.asarray(p, dtype=float)
    ca = _ca()
    if not is_casadi(p):
        p = np.atleast_1d(np.asarray(p, dtype=float))
        if p.size == 1:
            return float(p.ravel()[0])
        p = ca.DM(p.reshape(1, -1))
    if p.numel() == 1:
        return p
    if is_casadi(like) and p.shape == like.shape:  # already per frame
        return p
    if p.shape[1] == 1:  # column of per-muscle values -> row
        p = p.T
    if is_casadi(like):
        rows, cols = like.shape
        if p.shape[1] != cols and not (rows == 1 and cols == 1):
            raise DataError(
                f"a per-muscle vector has {p.shape[1]} values but the frame data have "
                f"{cols} muscle columns"
            )
        if rows > 1:
            p = ca.repmat(p, rows, 1)
    return p


def _frames(*values, symbolic=False):
    """All numpy arrays, or (if any value is CasADi, or ``symbolic``) all CasADi matrices."""
    if not (symbolic or is_casadi(*values)):
        return tuple(np.asarray(v, dtype=float) for v in values)
    ca = _ca()
    return tuple(v if is_casadi(v) else ca.DM(np.atleast_2d(np.asarray(v, dtype=float)))
                 for v in values)


# ------------------------------------------------------------------ curves
def active_force_length(normalized_fiber_length):
    """Active force-length multiplier f_l (dimensionless; 1 at optimal length)."""
    x = _asarray(normalized_fiber_length)
    out = 0.0
    for b1, b2, b3, b4 in _ACTIVE:
        out = out + b1 * _exp(-0.5 * (x - b2) ** 2 / (b3 + b4 * x) ** 2)
    return out


def passive_force_length(normalized_fiber_length):
    """Passive force-length multiplier f_p (dimensionless), softplus form of OpenSim's curve."""
    x = _asarray(normalized_fiber_length)
    e1, e2, e3 = _PASSIVE
    z = e2 * (x - e3)
    if is_casadi(z):
        ca = _ca()
        # overflow-safe softplus: max(z, 0) + log(1 + exp(-|z|))
        return e1 * (ca.fmax(z, 0) + ca.log(1 + ca.exp(-ca.fabs(z))))
    return e1 * np.logaddexp(0.0, z)


def force_velocity(normalized_fiber_velocity):
    """Force-velocity multiplier f_v (dimensionless); velocity in max-velocity units.

    Negative velocity = shortening: f_v(-1) = 0, f_v(0) = 1, f_v(1) ~ 1.50.
    """
    v = _asarray(normalized_fiber_velocity)
    d1, d2, d3, d4, d5, d6 = _FORCE_VELOCITY
    return d1 + d2 * _atan(d3 + d4 * _atan(d5 + d6 * v))


# ------------------------------------------------------------------ kinematics of the fibre
def _check_pennation(pennation):
    if pennation not in PENNATION_MODELS:
        raise ModelError(
            f"unknown pennation model '{pennation}' (use one of {', '.join(PENNATION_MODELS)})"
        )


def normalized_fiber_length(muscle_tendon_length, optimal_fiber_length, tendon_slack_length,
                            pennation_angle_at_optimal, pennation="constant_angle"):
    """Normalized fibre length (fibre length / optimal fibre length) for a rigid tendon.

    Lengths in m, angle in rad. ``pennation="constant_angle"`` (default, reference pipeline)
    or ``"constant_width"`` (OpenSim's MeyerFregly2016Muscle), see the module docstring.
    """
    _check_pennation(pennation)
    (lmt,) = _frames(muscle_tendon_length, symbolic=is_casadi(
        optimal_fiber_length, tendon_slack_length, pennation_angle_at_optimal))
    lopt = _per_muscle(optimal_fiber_length, lmt)
    lts = _per_muscle(tendon_slack_length, lmt)
    alpha = _per_muscle(pennation_angle_at_optimal, lmt)
    along = lmt - lts
    if pennation == "constant_angle":
        return along / (lopt * _cos(alpha))
    width = lopt * _sin(alpha)
    return _sqrt(along ** 2 + width ** 2) / lopt


def pennation_angle(muscle_tendon_length, optimal_fiber_length, tendon_slack_length,
                    pennation_angle_at_optimal, pennation="constant_angle"):
    """Pennation angle (rad) at the given muscle-tendon lengths (rigid tendon)."""
    _check_pennation(pennation)
    (lmt,) = _frames(muscle_tendon_length, symbolic=is_casadi(
        optimal_fiber_length, tendon_slack_length, pennation_angle_at_optimal))
    alpha = _per_muscle(pennation_angle_at_optimal, lmt)
    if pennation == "constant_angle":
        return alpha * (lmt * 0 + 1)
    lopt = _per_muscle(optimal_fiber_length, lmt)
    lts = _per_muscle(tendon_slack_length, lmt)
    width = lopt * _sin(alpha)
    fiber = _sqrt((lmt - lts) ** 2 + width ** 2)
    if is_casadi(fiber):
        return _ca().asin(width / fiber)
    return np.arcsin(width / fiber)


def _cos_pennation(lmt, lopt, lts, alpha, pennation):
    if pennation == "constant_angle":
        return _cos(alpha)
    along = lmt - lts
    width = lopt * _sin(alpha)
    return along / _sqrt(along ** 2 + width ** 2)


def normalized_fiber_velocity(muscle_tendon_velocity, optimal_fiber_length,
                              pennation_angle_at_optimal, max_contraction_velocity=10.0,
                              pennation="constant_angle", muscle_tendon_length=None,
                              tendon_slack_length=None):
    """Normalized fibre velocity (fibre velocity / (v_max * optimal fibre length)).

    ``muscle_tendon_velocity`` in m/s (positive = lengthening), ``max_contraction_velocity``
    in optimal fibre lengths per second (default 10). ``"constant_angle"``:
    v / (v_max l_o cos(alpha_o)); ``"constant_width"`` (OpenSim) needs
    ``muscle_tendon_length`` and ``tendon_slack_length``: v cos(alpha) / (v_max l_o).
    """
    _check_pennation(pennation)
    (vmt,) = _frames(muscle_tendon_velocity, symbolic=is_casadi(
        optimal_fiber_length, pennation_angle_at_optimal, max_contraction_velocity,
        tendon_slack_length))
    lopt = _per_muscle(optimal_fiber_length, vmt)
    alpha = _per_muscle(pennation_angle_at_optimal, vmt)
    vmax = _per_muscle(max_contraction_velocity, vmt)
    if pennation == "constant_angle":
        return vmt / (vmax * lopt * _cos(alpha))
    if muscle_tendon_length is None or tendon_slack_length is None:
        raise ModelError(
            "pennation='constant_width' needs muscle_tendon_length and tendon_slack_length"
        )
    (lmt,) = _frames(muscle_tendon_length, symbolic=is_casadi(vmt))
    lts = _per_muscle(tendon_slack_length, lmt)
    cos_alpha = _cos_pennation(lmt, lopt, lts, alpha, pennation)
    return vmt * cos_alpha / (vmax * lopt)


# ------------------------------------------------------------------ parameters
@dataclass
class MuscleParameters:
    """Rigid-tendon Hill parameters of ``n`` muscles (arrays of shape (n,), SI units).

    ``max_isometric_force`` N, ``optimal_fiber_length`` m, ``tendon_slack_length`` m,
    ``pennation_angle_at_optimal`` rad, ``max_contraction_velocity`` optimal fibre
    lengths per second (default 10, as in the reference pipeline).
    """

    names: list
    max_isometric_force: np.ndarray
    optimal_fiber_length: np.ndarray
    tendon_slack_length: np.ndarray
    pennation_angle_at_optimal: np.ndarray
    max_contraction_velocity: np.ndarray = field(default=None)

    _ARRAYS = ("max_isometric_force", "optimal_fiber_length", "tendon_slack_length",
               "pennation_angle_at_optimal", "max_contraction_velocity")

    def __post_init__(self):
        self.names = [str(n) for n in self.names]
        n = len(self.names)
        if len(set(self.names)) != n:
            dup = sorted({m for m in self.names if self.names.count(m) > 1})
            raise ModelError(f"muscle names repeat: {', '.join(dup)}")
        if self.max_contraction_velocity is None:
            self.max_contraction_velocity = np.full(n, 10.0)
        for key in self._ARRAYS:
            value = np.asarray(getattr(self, key), dtype=float)
            if value.ndim == 0:
                value = np.full(n, float(value))
            if value.shape != (n,):
                raise ModelError(f"{key} has shape {value.shape}; expected ({n},) (one per muscle)")
            for name, v in zip(self.names, value):
                if not np.isfinite(v):
                    raise ModelError(f"muscle '{name}': {key} is not finite ({v})")
                if key != "pennation_angle_at_optimal" and v <= 0:
                    raise ModelError(f"muscle '{name}': {key} must be positive, got {v}")
                if key == "pennation_angle_at_optimal" and not 0 <= v < np.pi / 2:
                    raise ModelError(
                        f"muscle '{name}': pennation angle {v} rad is outside [0, pi/2)")
            setattr(self, key, value)

    def __len__(self):
        return len(self.names)

    @classmethod
    def from_osim(cls, path, muscle_names=None) -> "MuscleParameters":
        """Read the parameters of ``muscle_names`` (default: all) from an .osim file."""
        from .opensim_bridge import call

        info = call("model_info", str(path))
        by_name = {m["name"]: m for m in info["muscles"]}
        if muscle_names is None:
            muscle_names = [m["name"] for m in info["muscles"]]
        rows = []
        for name in muscle_names:
            if name not in by_name:
                raise ModelError(f"{path}: no muscle named '{name}'")
            rows.append(by_name[name])
        return cls(
            names=list(muscle_names),
            **{k: np.array([r[k] for r in rows], dtype=float) for k in cls._ARRAYS},
        )

    def subset(self, muscle_names) -> "MuscleParameters":
        """The parameters of the listed muscles, in that order."""
        index = {n: i for i, n in enumerate(self.names)}
        missing = [n for n in muscle_names if n not in index]
        if missing:
            raise ModelError(f"no parameters for muscle(s): {', '.join(missing)}")
        idx = [index[n] for n in muscle_names]
        return MuscleParameters(list(muscle_names),
                                **{k: getattr(self, k)[idx] for k in self._ARRAYS})

    def scaled(self, optimal_fiber_length_scale=1.0, tendon_slack_length_scale=1.0,
               max_isometric_force_scale=1.0) -> "MuscleParameters":
        """A copy with optimal fibre lengths, tendon slack lengths, forces multiplied
        by the given scale factors (scalars or one per muscle)."""
        def scale(value):
            return np.asarray(value, dtype=float)

        return replace(
            self,
            names=list(self.names),
            optimal_fiber_length=self.optimal_fiber_length * scale(optimal_fiber_length_scale),
            tendon_slack_length=self.tendon_slack_length * scale(tendon_slack_length_scale),
            max_isometric_force=self.max_isometric_force * scale(max_isometric_force_scale),
        )

    def to_dict(self) -> dict:
        """Plain JSON-ready dict (lists of floats)."""
        out = {"names": list(self.names)}
        out.update({k: getattr(self, k).tolist() for k in self._ARRAYS})
        return out

    @classmethod
    def from_dict(cls, data: dict) -> "MuscleParameters":
        missing = [k for k in ("names",) + cls._ARRAYS[:4] if k not in data]
        if missing:
            raise ModelError(f"muscle parameters lack: {', '.join(missing)}")
        return cls(**{k: data[k] for k in ("names",) + cls._ARRAYS if k in data})


# ------------------------------------------------------------------ forces and moments
def _param(value, like):
    return _per_muscle(value, like)



def _resolved_parameters(params, lmt, optimal_fiber_length, tendon_slack_length,
                         max_isometric_force):
    """Optimal fibre length, tendon slack length (m), max isometric force (N) and pennation
    at optimal length (rad) shaped like ``lmt``; given overrides (e.g. CasADi design
    variables) replace the values of ``params``."""
    def pick(override, default):
        return _param(default if override is None else override, lmt)

    return (pick(optimal_fiber_length, params.optimal_fiber_length),
            pick(tendon_slack_length, params.tendon_slack_length),
            pick(max_isometric_force, params.max_isometric_force),
            _param(params.pennation_angle_at_optimal, lmt))

def muscle_tendon_force(activation, muscle_tendon_length, muscle_tendon_velocity,
                        params: MuscleParameters, pennation="constant_angle",
                        optimal_fiber_length=None, tendon_slack_length=None,
                        max_isometric_force=None, fiber_damping=0.0):
    """Tendon force (N) of a rigid-tendon Hill muscle, arrays (n_frames, n_muscles).

    F = F_o [a f_l(l~) f_v(v~) + f_p(l~) + beta v~] cos(alpha). ``activation`` in [0, 1],
    lengths in m, velocities in m/s (positive = lengthening). ``optimal_fiber_length``,
    ``tendon_slack_length``, ``max_isometric_force`` override the values of ``params``
    (e.g. CasADi design variables); ``fiber_damping`` beta (OpenSim's ``fiber_damping``,
    0 in the reference pipeline).
    """
    _check_pennation(pennation)
    act, lmt, vmt = _frames(activation, muscle_tendon_length, muscle_tendon_velocity,
                            symbolic=is_casadi(optimal_fiber_length, tendon_slack_length,
                                               max_isometric_force))
    lopt, lts, fmax, alpha = _resolved_parameters(params, lmt, optimal_fiber_length,
                                                  tendon_slack_length, max_isometric_force)
    vmax = _param(params.max_contraction_velocity, lmt)
    lm = normalized_fiber_length(lmt, lopt, lts, alpha, pennation)
    cos_alpha = _cos_pennation(lmt, lopt, lts, alpha, pennation)
    if pennation == "constant_angle":
        vm = vmt / (vmax * lopt * cos_alpha)
    else:
        vm = vmt * cos_alpha / (vmax * lopt)
    fiber = act * active_force_length(lm) * force_velocity(vm) + passive_force_length(lm)
    if fiber_damping:
        fiber = fiber + fiber_damping * vm
    return fmax * fiber * cos_alpha


def passive_muscle_force(muscle_tendon_length, params: MuscleParameters,
                         pennation="constant_angle", optimal_fiber_length=None,
                         tendon_slack_length=None, max_isometric_force=None):
    """Passive tendon force F_o f_p(l~) cos(alpha) (N), arrays (n_frames, n_muscles)."""
    _check_pennation(pennation)
    (lmt,) = _frames(muscle_tendon_length, symbolic=is_casadi(
        optimal_fiber_length, tendon_slack_length, max_isometric_force))
    lopt, lts, fmax, alpha = _resolved_parameters(params, lmt, optimal_fiber_length,
                                                  tendon_slack_length, max_isometric_force)
    lm = normalized_fiber_length(lmt, lopt, lts, alpha, pennation)
    return fmax * passive_force_length(lm) * _cos_pennation(lmt, lopt, lts, alpha, pennation)


def muscle_moments(forces, moment_arms):
    """Joint moments (N m), (n_frames, n_coordinates), from tendon forces (n_frames, n_muscles)
    and moment arms (n_frames, n_muscles, n_coordinates) in m.

    CasADi: ``forces`` may be symbolic; ``moment_arms`` is a numeric 3-D array or a list
    of ``n_coordinates`` (n_frames, n_muscles) matrices (numeric or symbolic).
    """
    if not is_casadi(forces) and not isinstance(moment_arms, (list, tuple)):
        forces = np.asarray(forces, dtype=float)
        arms = np.asarray(moment_arms, dtype=float)
        if arms.ndim != 3 or arms.shape[:2] != forces.shape[-2:] and arms.shape[:2] != forces.shape:
            raise DataError(
                f"moment arms of shape {arms.shape} do not match forces {forces.shape} "
                "(need (n_frames, n_muscles, n_coordinates))"
            )
        return np.einsum("nm,nmc->nc", np.atleast_2d(forces), arms)
    ca = _ca()
    if isinstance(moment_arms, (list, tuple)):
        per_coordinate = list(moment_arms)
    else:
        arms = np.asarray(moment_arms, dtype=float)
        per_coordinate = [arms[:, :, k] for k in range(arms.shape[2])]
    if not is_casadi(forces):
        forces = ca.DM(np.atleast_2d(np.asarray(forces, dtype=float)))
    columns = []
    for arm in per_coordinate:
        arm = arm if is_casadi(arm) else ca.DM(np.atleast_2d(arm))
        if arm.shape != forces.shape:
            raise DataError(f"moment arms {arm.shape} do not match forces {forces.shape}")
        columns.append(ca.sum2(forces * arm))
    return ca.horzcat(*columns)


# ------------------------------------------------------------------ EMG to activation
def excitation_from_emg(emg, time, electromechanical_delay, emg_scale=1.0, output_time=None):
    """Muscle excitation e(t) = emg_scale * EMG(t - delay), (n_out, n_channels).

    ``emg`` (n_samples, n_channels) sampled at ``time`` (s, increasing), delays (s) and
    scale factors scalars or one per channel. EMG is interpolated linearly; times before
    the first sample use the first sample (so keep a delay margin before the analysed
    window, as the reference pipeline's EMG files do). ``output_time`` (default ``time``)
    gives the frames wanted. With a CasADi delay or scale the result is a CasADi
    expression differentiable w.r.t. both.
    """
    time = np.asarray(time, dtype=float).ravel()
    if is_casadi(emg):
        raise DataError("EMG data must be numeric (the delay and scale may be symbolic)")
    emg = np.asarray(emg, dtype=float)
    if emg.ndim == 1:
        emg = emg[:, None]
    if emg.shape[0] != time.size:
        raise DataError(f"EMG has {emg.shape[0]} samples but time has {time.size}")
    if time.size < 2 or np.any(np.diff(time) <= 0):
        raise DataError("EMG time must be strictly increasing with at least 2 samples")
    if not np.isfinite(emg).all():
        row, col = np.argwhere(~np.isfinite(emg))[0]
        raise DataError(f"EMG is not finite at sample {row}, channel {col}")
    out_t = time if output_time is None else np.asarray(output_time, dtype=float).ravel()
    n_ch = emg.shape[1]
    if not is_casadi(electromechanical_delay, emg_scale):
        delay = np.broadcast_to(np.asarray(electromechanical_delay, dtype=float), (n_ch,))
        scale = np.broadcast_to(np.asarray(emg_scale, dtype=float), (n_ch,))
        shifted = out_t[:, None] - delay[None, :]
        out = np.empty((out_t.size, n_ch))
        for j in range(n_ch):
            out[:, j] = np.interp(shifted[:, j], time, emg[:, j])
        return out * scale[None, :]
    ca = _ca()
    delay = electromechanical_delay
    scale = emg_scale

    def pick(value, j):
        if is_casadi(value):
            return value if value.numel() == 1 else value[j]
        value = np.broadcast_to(np.asarray(value, dtype=float), (n_ch,))
        return float(value[j])

    columns = []
    for j in range(n_ch):
        interp = ca.interpolant(f"emg_{j}", "linear", [time], emg[:, j])
        t = ca.fmin(ca.fmax(ca.DM(out_t) - pick(delay, j), time[0]), time[-1])
        columns.append(pick(scale, j) * interp(t.T).T)
    return ca.horzcat(*columns)


def activation_dynamics(excitation, time_step, activation_time_constant,
                        deactivation_ratio=4.0, initial_activation=None):
    """Neural activation u (n_frames, n_muscles) from excitation e by the discretized
    first-order dynamics du/dt = (c1 e + c2)(e - u) (dissertation Appendix A, eq. 4):

        u_i = [2 dt (c1 e_i + c2) e_i + 4 u_{i-1} - u_{i-2}] / [2 dt (c1 e_i + c2) + 3]

    with c1 = 1/tau_act - 1/tau_deact, c2 = 1/tau_deact, tau_deact = deactivation_ratio *
    tau_act (4 in the method). ``time_step`` dt in s, time constants in s (scalar or one
    per muscle; may be CasADi symbols). The history before the first frame is
    u_{-1} = u_0 = ``initial_activation`` (default: the first excitation, i.e. the muscle
    starts in steady state).
    """
    dt = float(time_step)
    if dt <= 0:
        raise DataError(f"time_step must be positive, got {dt}")
    symbolic = is_casadi(excitation, activation_time_constant, initial_activation)
    if not symbolic:
        e = np.asarray(excitation, dtype=float)
        if e.ndim == 1:
            e = e[:, None]
        tau = np.broadcast_to(np.asarray(activation_time_constant, dtype=float), e.shape[1:])
        if np.any(tau <= 0):
            raise DataError("activation time constants must be positive")
        tau_d = deactivation_ratio * tau
        c1, c2 = 1.0 / tau - 1.0 / tau_d, 1.0 / tau_d
        u = np.empty_like(e)
        first = e[0] if initial_activation is None else np.broadcast_to(
            np.asarray(initial_activation, dtype=float), e.shape[1:])
        prev2 = prev1 = np.array(first, dtype=float)
        for i in range(e.shape[0]):
            k = 2.0 * dt * (c1 * e[i] + c2)
            u[i] = (k * e[i] + 4.0 * prev1 - prev2) / (k + 3.0)
            prev2, prev1 = prev1, u[i]
        return u
    ca = _ca()
    e = excitation if is_casadi(excitation) else ca.DM(np.atleast_2d(np.asarray(excitation, float)))
    n_frames, n_mus = e.shape
    tau = _per_muscle(activation_time_constant, e[0, :])
    tau_d = deactivation_ratio * tau
    c1, c2 = 1.0 / tau - 1.0 / tau_d, 1.0 / tau_d
    if initial_activation is None:
        first = e[0, :]
    else:
        first = _per_muscle(initial_activation, e[0, :])
        if not is_casadi(first):
            first = ca.DM(np.broadcast_to(np.asarray(first, float), (1, n_mus)))
    prev2 = prev1 = first
    rows = []
    for i in range(n_frames):
        ei = e[i, :]
        k = 2.0 * dt * (c1 * ei + c2)
        ui = (k * ei + 4.0 * prev1 - prev2) / (k + 3.0)
        rows.append(ui)
        prev2, prev1 = prev1, ui
    return ca.vertcat(*rows)


def nonlinear_activation(neural_activation, shape_factor):
    """Muscle activation from neural activation (dissertation Appendix A, eq. 7):

        a = (1 - c3) u + c3 [g1 / (g2 (u + g3)^g4 + g5) + 1]

    ``shape_factor`` c3 (scalar or one per muscle) from 0 (linear, a = u) to 0.35
    (strongly nonlinear); g1..g5 = -7.623, 29.280, 0.884, 17.227, 4.108.
    """
    (u,) = _frames(neural_activation, symbolic=is_casadi(shape_factor))
    c3 = _per_muscle(shape_factor, u)
    g1, g2, g3, g4, g5 = _NONLINEAR
    curve = g1 / (g2 * (u + g3) ** g4 + g5) + 1.0
    return (1.0 - c3) * u + c3 * curve


def emg_to_activation(emg, time, electromechanical_delay, activation_time_constant,
                      shape_factor, emg_scale=1.0, output_time=None,
                      deactivation_ratio=4.0):
    """Muscle activation (n_frames, n_channels) from processed EMG: delay and scale
    (:func:`excitation_from_emg`), first-order dynamics (:func:`activation_dynamics`,
    time step = the spacing of ``output_time``, which must be uniform), nonlinearity
    (:func:`nonlinear_activation`). ``output_time`` defaults to ``time``.
    """
    out_t = np.asarray(time if output_time is None else output_time, dtype=float).ravel()
    steps = np.diff(out_t)
    if out_t.size < 2 or not np.allclose(steps, steps[0], rtol=1e-6, atol=1e-12):
        raise DataError("emg_to_activation needs uniformly spaced output times")
    e = excitation_from_emg(emg, time, electromechanical_delay, emg_scale, out_t)
    u = activation_dynamics(e, steps[0], activation_time_constant, deactivation_ratio)
    return nonlinear_activation(u, shape_factor)


# ------------------------------------------------------------------ elastic tendon
# DeGrooteFregly2016Muscle curves with the constants of OpenSim 4.6 (De Groote et al. 2016,
# Ann Biomed Eng 44:2922-2936, supplement; OpenSim adjusted b11, d1, d4 so that the curves
# pass through f_l(1) = 1, f_v(-1) = 0, f_v(0) = 1, and the tendon curve, see below).
_DGF_ACTIVE = (
    (0.8150671134243542, 1.055033428970575, 0.162384573599574, 0.063303448465465),
    (0.433004984392647, 0.716775413397760, -0.029947116970696, 0.200356847296188),
    (0.1, 1.0, 0.353553390593274, 0.0),
)
_DGF_FORCE_VELOCITY = (-0.3211346127989808, -8.149, -0.374, 0.8825327733249912)
_DGF_PASSIVE_SHAPE = 4.0  # kPE
_DGF_MIN_FIBER_LENGTH = 0.2  # the passive curve is 0 here

#: Tendon force-length curve f_T = c1 exp(k_T (l~_T - c2)) - c3 as in OpenSim 4.6's
#: DeGrooteFregly2016Muscle: (c1, c2, c3) = (0.2, 1.0, 0.2), so f_T(1) = 0 at slack length.
TENDON_CURVE = (0.2, 1.0, 0.2)
#: The constants published by De Groote et al. (2016): (0.2, 0.995, 0.25) with k_T = 35
#: (f_T(1) = -0.013); pass ``tendon_constants=PUBLISHED_TENDON_CURVE`` to use them.
PUBLISHED_TENDON_CURVE = (0.2, 0.995, 0.25)
#: Tendon strain at max isometric force (4.9 %); k_T = ln((1 + c3) / c1) / (1 + strain - c2).
TENDON_STRAIN_AT_ONE_NORM_FORCE = 0.049
#: Activation used by the elastic-tendon fibre states is at least this: with a f_l -> 0
#: the fibre velocity no longer sets the fibre force and the explicit ODE (force-velocity
#: inverted) is undefined. OpenSim 4.6's DeGrooteFregly2016Muscle defaults to 0.
MINIMUM_ACTIVATION = 0.01


def degroote_fregly_active_force_length(normalized_fiber_length):
    """Active force-length multiplier of DeGrooteFregly2016Muscle (1 at optimal length)."""
    x = np.asarray(normalized_fiber_length, dtype=float)
    out = 0.0
    for b1, b2, b3, b4 in _DGF_ACTIVE:
        out = out + b1 * np.exp(-0.5 * (x - b2) ** 2 / (b3 + b4 * x) ** 2)
    return out


def degroote_fregly_passive_force_length(normalized_fiber_length, strain_at_one_norm_force=0.6):
    """Passive force-length multiplier of DeGrooteFregly2016Muscle (OpenSim 4.6):
    [exp(k (l~ - 1) / e0) - exp(k (0.2 - 1) / e0)] / [exp(k) - exp(k (0.2 - 1) / e0)],
    k = 4, e0 = ``strain_at_one_norm_force`` (0.6): 0 at l~ = 0.2, 1 at l~ = 1 + e0."""
    x = np.asarray(normalized_fiber_length, dtype=float)
    k, e0 = _DGF_PASSIVE_SHAPE, float(strain_at_one_norm_force)
    offset = np.exp(k * (_DGF_MIN_FIBER_LENGTH - 1.0) / e0)
    return (np.exp(k * (x - 1.0) / e0) - offset) / (np.exp(k) - offset)


def degroote_fregly_force_velocity(normalized_fiber_velocity):
    """Force-velocity multiplier of DeGrooteFregly2016Muscle, d1 ln(w + sqrt(w^2 + 1)) + d4
    with w = d2 v~ + d3 (v~ in max-velocity units, negative = shortening)."""
    d1, d2, d3, d4 = _DGF_FORCE_VELOCITY
    w = d2 * np.asarray(normalized_fiber_velocity, dtype=float) + d3
    return d1 * np.arcsinh(w) + d4


def degroote_fregly_force_velocity_inverse(force_velocity_multiplier):
    """Normalized fibre velocity at a force-velocity multiplier (inverse of
    :func:`degroote_fregly_force_velocity`, defined for every multiplier)."""
    d1, d2, d3, d4 = _DGF_FORCE_VELOCITY
    f = np.asarray(force_velocity_multiplier, dtype=float)
    return (np.sinh((f - d4) / d1) - d3) / d2


def _meyer_fregly_force_velocity_range():
    d1, d2, d3, d4, _d5, _d6 = _FORCE_VELOCITY
    return (d1 + d2 * np.arctan(d3 - 0.5 * np.pi * d4), d1 + d2 * np.arctan(d3 + 0.5 * np.pi * d4))


def force_velocity_inverse(force_velocity_multiplier):
    """Normalized fibre velocity at a force-velocity multiplier of :func:`force_velocity`
    (MeyerFregly2016Muscle). The curve is bounded (about -0.20 to 1.53 as v~ -> -inf,
    +inf); multipliers outside are clipped 1e-9 inside the range, where the velocity is
    large but finite."""
    d1, d2, d3, d4, d5, d6 = _FORCE_VELOCITY
    low, high = _meyer_fregly_force_velocity_range()
    span = high - low
    f = np.clip(np.asarray(force_velocity_multiplier, dtype=float), low + 1e-9 * span,
                high - 1e-9 * span)
    return (np.tan((np.tan((f - d1) / d2) - d3) / d4) - d5) / d6


@dataclass(frozen=True)
class MuscleCurves:
    """A set of dimensionless Hill curves (functions of normalized length / velocity)."""

    name: str
    active_force_length: object
    passive_force_length: object
    force_velocity: object
    force_velocity_inverse: object


#: The curve sets the elastic-tendon model can use: ``"meyer_fregly"`` (this module's
#: curves, the reference pipeline's) and ``"degroote_fregly"`` (OpenSim's
#: DeGrooteFregly2016Muscle, used to check the solver against OpenSim).
CURVES = {
    "meyer_fregly": MuscleCurves("meyer_fregly", active_force_length, passive_force_length,
                                 force_velocity, force_velocity_inverse),
    "degroote_fregly": MuscleCurves("degroote_fregly", degroote_fregly_active_force_length,
                                    degroote_fregly_passive_force_length,
                                    degroote_fregly_force_velocity,
                                    degroote_fregly_force_velocity_inverse),
}


def _curves(curves):
    if isinstance(curves, MuscleCurves):
        return curves
    if curves not in CURVES:
        raise ModelError(f"unknown muscle curves '{curves}' (use one of {', '.join(CURVES)})")
    return CURVES[curves]


def _tendon_stiffness(strain_at_one_norm_force, constants):
    c1, c2, c3 = constants
    strain = float(strain_at_one_norm_force)
    if strain <= 0:
        raise ModelError(f"tendon strain at max isometric force must be > 0, got {strain}")
    return np.log((1.0 + c3) / c1) / (1.0 + strain - c2)


def tendon_force_length(normalized_tendon_length,
                        strain_at_one_norm_force=TENDON_STRAIN_AT_ONE_NORM_FORCE,
                        constants=TENDON_CURVE):
    """Normalized tendon force f_T = c1 exp(k_T (l~_T - c2)) - c3 (De Groote et al. 2016),
    l~_T = tendon length / tendon slack length; k_T = ln((1 + c3) / c1) / (1 + strain - c2)
    so that f_T = 1 at ``strain_at_one_norm_force`` (default 4.9 %). ``constants``
    (c1, c2, c3): :data:`TENDON_CURVE` (OpenSim 4.6, default) or
    :data:`PUBLISHED_TENDON_CURVE`."""
    c1, c2, c3 = constants
    k = _tendon_stiffness(strain_at_one_norm_force, constants)
    if is_casadi(normalized_tendon_length):  # CasADi expression (exact derivatives)
        return c1 * _ca().exp(k * (normalized_tendon_length - c2)) - c3
    x = np.asarray(normalized_tendon_length, dtype=float)
    with np.errstate(over="ignore"):
        return c1 * np.exp(k * (x - c2)) - c3


def tendon_length_from_force(normalized_tendon_force,
                             strain_at_one_norm_force=TENDON_STRAIN_AT_ONE_NORM_FORCE,
                             constants=TENDON_CURVE):
    """Normalized tendon length at a normalized tendon force (> -c3), the inverse of
    :func:`tendon_force_length`."""
    c1, c2, c3 = constants
    k = _tendon_stiffness(strain_at_one_norm_force, constants)
    if is_casadi(normalized_tendon_force):  # CasADi expression (exact derivatives)
        return _ca().log((normalized_tendon_force + c3) / c1) / k + c2
    f = np.asarray(normalized_tendon_force, dtype=float)
    return np.log((f + c3) / c1) / k + c2


def _fiber_along_tendon(normalized_fiber_length, lopt, alpha, pennation):
    """Fibre length projected on the tendon (m) and cos(pennation angle)."""
    fiber = normalized_fiber_length * lopt
    if pennation == "constant_angle":
        return fiber * np.cos(alpha), np.cos(alpha) + 0.0 * fiber
    width = lopt * np.sin(alpha)
    along = np.sqrt(np.maximum(fiber ** 2 - width ** 2, 0.0))
    return along, along / fiber


def _fiber_length_from_along(along, lopt, alpha, pennation):
    """Normalized fibre length whose projection on the tendon is ``along`` (m)."""
    if pennation == "constant_angle":
        return along / (lopt * np.cos(alpha))
    return np.sqrt(along ** 2 + (lopt * np.sin(alpha)) ** 2) / lopt


@dataclass
class _TendonModel:
    """Per-muscle constants of the elastic-tendon equilibrium (arrays (n_muscles,))."""

    fmax: np.ndarray
    lopt: np.ndarray
    lts: np.ndarray
    alpha: np.ndarray
    vmax: np.ndarray
    curves: MuscleCurves
    pennation: str
    strain: float
    constants: tuple
    damping: float

    def forces(self, lm, vm):
        """Fibre multipliers f_l, f_v, f_p at normalized length ``lm`` and velocity ``vm``."""
        f_l = self.curves.active_force_length(lm)
        f_v = self.curves.force_velocity(vm)
        f_p = self.curves.passive_force_length(lm)
        return f_l, f_v, f_p

    def residual(self, act, lmt, lm, vm):
        """f_T(l_T / l_Ts) - (a f_l f_v + f_p + beta v~) cos(alpha): tendon minus fibre force
        along the tendon, in units of F_max."""
        along, cos_alpha = _fiber_along_tendon(lm, self.lopt, self.alpha, self.pennation)
        f_t = tendon_force_length((lmt - along) / self.lts, self.strain, self.constants)
        f_l, f_v, f_p = self.forces(lm, vm)
        return f_t - (act * f_l * f_v + f_p + self.damping * vm) * cos_alpha

    def bracket(self, lmt, names, where):
        """Normalized fibre lengths at which the tendon force is 5 F_max (short fibre) and
        0.95 c3 F_max below zero (long fibre): the equilibrium lies between."""
        c3 = self.constants[2]
        tendon_long = self.lts * tendon_length_from_force(5.0, self.strain, self.constants)
        tendon_short = self.lts * tendon_length_from_force(-0.95 * c3, self.strain,
                                                           self.constants)
        too_short = lmt <= self.lts * tendon_length_from_force(0.0, self.strain, self.constants)
        if np.any(too_short):
            j = int(np.argmax(np.any(np.atleast_2d(too_short), axis=0)))
            raise ModelError(f"muscle '{names[j]}' ({where}): muscle-tendon length "
                             f"{float(np.atleast_1d(lmt)[j]):.4g} m is not longer than its "
                             f"slack tendon ({self.lts[j]:.4g} m); no elastic-tendon state")
        floor = 1e-6 * self.lopt
        low = _fiber_length_from_along(np.maximum(lmt - tendon_long, floor), self.lopt,
                                       self.alpha, self.pennation)
        high = _fiber_length_from_along(np.maximum(lmt - tendon_short, 2 * floor), self.lopt,
                                        self.alpha, self.pennation)
        return low, high


def _solve_decreasing(fun, low, high, guess, names, where, tol=1e-11, max_iter=100):
    """Root of ``fun`` (vectorized over muscles) with fun(low) > 0 > fun(high): Newton
    steps with a finite-difference slope, bisection whenever a step leaves the bracket."""
    with np.errstate(over="ignore", invalid="ignore"):
        r_low, r_high = fun(low), fun(high)
        bad = ~((r_low > 0) & (r_high < 0))
        if np.any(bad):
            j = int(np.argmax(bad))
            raise ModelError(f"muscle '{names[j]}' ({where}): no tendon-fibre force "
                             f"equilibrium between normalized fibre lengths {low[j]:.4g} "
                             f"and {high[j]:.4g}")
        x = np.where((guess > low) & (guess < high), guess, 0.5 * (low + high))
        for _ in range(max_iter):
            r = fun(x)
            positive = r > 0
            low = np.where(positive, x, low)
            high = np.where(positive, high, x)
            if np.all((np.abs(r) < tol) | (high - low < 1e-14)):
                return x, r
            done = np.abs(r) < tol  # converged muscles stay where they are
            step = 1e-7 * np.maximum(x, 1e-3)
            slope = (fun(x + step) - r) / step
            newton = np.where(done, x, x - r / slope)
            inside = np.isfinite(newton) & (newton >= low) & (newton <= high)
            x = np.where(inside, newton, 0.5 * (low + high))
    j = int(np.argmax(np.abs(r)))
    raise ModelError(f"muscle '{names[j]}' ({where}): the tendon-fibre force equilibrium did "
                     f"not converge (residual {r[j]:.3g} F_max)")


def _tendon_model(params, pennation, curves, tendon_strain, tendon_constants, fiber_damping):
    _check_pennation(pennation)
    return _TendonModel(np.asarray(params.max_isometric_force, float),
                        np.asarray(params.optimal_fiber_length, float),
                        np.asarray(params.tendon_slack_length, float),
                        np.asarray(params.pennation_angle_at_optimal, float),
                        np.asarray(params.max_contraction_velocity, float),
                        _curves(curves), pennation, float(tendon_strain),
                        tuple(tendon_constants), float(fiber_damping))


def elastic_tendon_equilibrium(activation, muscle_tendon_length, params: MuscleParameters,
                               pennation="constant_angle", curves="meyer_fregly",
                               tendon_strain=TENDON_STRAIN_AT_ONE_NORM_FORCE,
                               tendon_constants=TENDON_CURVE):
    """Static equilibrium (fibre velocity 0) of elastic-tendon muscles: the normalized fibre
    length l~ at which F_max f_T(l_T / l_Ts) = F_max (a f_l(l~) + f_p(l~)) cos(alpha),
    with l_T = l_MT - l_M cos(alpha). Arrays (n_frames, n_muscles) (or (n_muscles,));
    activation 0-1, lengths in m. Returns the normalized fibre length."""
    model = _tendon_model(params, pennation, curves, tendon_strain, tendon_constants, 0.0)
    act = np.asarray(activation, float)
    lmt = np.asarray(muscle_tendon_length, float)
    act, lmt = np.broadcast_arrays(act, lmt)
    out = np.empty(lmt.shape)
    rows_a, rows_l, rows_o = np.atleast_2d(act), np.atleast_2d(lmt), np.atleast_2d(out)
    for i in range(rows_l.shape[0]):
        a_i, l_i = rows_a[i], rows_l[i]
        low, high = model.bracket(l_i, params.names, f"frame {i}")
        rows_o[i], _ = _solve_decreasing(lambda x: model.residual(a_i, l_i, x, 0.0), low, high,
                                         0.5 * (low + high), params.names, f"frame {i}")
    return out if out.ndim > 1 else rows_o[0]


def elastic_tendon_fiber_velocity(activation, muscle_tendon_length, muscle_tendon_velocity,
                                  normalized_fiber_length, params: MuscleParameters,
                                  pennation="constant_angle", curves="meyer_fregly",
                                  tendon_strain=TENDON_STRAIN_AT_ONE_NORM_FORCE,
                                  tendon_constants=TENDON_CURVE):
    """Fibre velocity (m/s, negative = shortening) of the explicit elastic-tendon ODE at a
    state: the tendon force F_max f_T(l_T / l_Ts) fixes the fibre force, so
    f_v = (f_T / cos(alpha) - f_p) / (a f_l) and v~ = f_v^{-1}(f_v),
    v_M = v~ v_max l_opt. ``muscle_tendon_velocity`` does not enter (the tendon velocity is
    v_MT minus the fibre velocity along the tendon); it is accepted so that the call reads
    like the state it describes. Activation is raised to :data:`MINIMUM_ACTIVATION`."""
    model = _tendon_model(params, pennation, curves, tendon_strain, tendon_constants, 0.0)
    del muscle_tendon_velocity
    act = np.maximum(np.asarray(activation, float), MINIMUM_ACTIVATION)
    lm = np.asarray(normalized_fiber_length, float)
    lmt = np.asarray(muscle_tendon_length, float)
    along, cos_alpha = _fiber_along_tendon(lm, model.lopt, model.alpha, pennation)
    f_t = tendon_force_length((lmt - along) / model.lts, model.strain, model.constants)
    f_l = model.curves.active_force_length(lm)
    f_p = model.curves.passive_force_length(lm)
    f_v = (f_t / cos_alpha - f_p) / (act * f_l)
    return model.curves.force_velocity_inverse(f_v) * model.vmax * model.lopt


@dataclass
class ElasticTendonStates:
    """Fibre and tendon states of elastic-tendon muscles over a trial; arrays
    (n_frames, n_muscles), SI units (m, m/s, N, rad).

    ``fiber_velocity`` is negative when shortening; ``active_fiber_force`` =
    F_max a f_l f_v and ``passive_fiber_force`` = F_max f_p act along the fibre;
    ``tendon_force`` = F_max f_T equals their sum times cos(pennation) up to
    ``max_residual`` (N). ``periodicity_gap`` (per muscle, m) is |l_M(end) - l_M(start)|
    of the returned cycle.
    """

    time: np.ndarray
    names: list
    activation: np.ndarray
    fiber_length: np.ndarray
    normalized_fiber_length: np.ndarray
    fiber_velocity: np.ndarray
    normalized_fiber_velocity: np.ndarray
    pennation_angle: np.ndarray
    tendon_length: np.ndarray
    tendon_velocity: np.ndarray
    tendon_force: np.ndarray
    active_fiber_force: np.ndarray
    passive_fiber_force: np.ndarray
    active_force_length_multiplier: np.ndarray
    force_velocity_multiplier: np.ndarray
    max_residual: float
    periodicity_gap: np.ndarray


def elastic_tendon_states(time, activation, muscle_tendon_length, params: MuscleParameters,
                          muscle_tendon_velocity=None, pennation="constant_angle",
                          curves="meyer_fregly", tendon_strain=TENDON_STRAIN_AT_ONE_NORM_FORCE,
                          tendon_constants=TENDON_CURVE, substeps=10, periodic=True,
                          minimum_activation=MINIMUM_ACTIVATION,
                          fiber_damping=0.0) -> ElasticTendonStates:
    """Fibre states with an elastic tendon for activation a(t) and muscle-tendon length
    l_MT(t) (arrays (n_frames, n_muscles); ``time`` in s, uniform or not).

    Model: the muscle parameters of ``params`` (optimal fibre length, tendon slack length,
    max isometric force, pennation at optimal length, max contraction velocity), the
    ``curves`` of :data:`CURVES` (default: this module's MeyerFregly2016Muscle curves),
    the De Groote-Fregly (2016) tendon curve :func:`tendon_force_length` (4.9 % strain at
    F_max by default), and the force equilibrium
    F_max f_T(l_T / l_Ts) = F_max (a f_l(l~) f_v(v~) + f_p(l~) + beta v~) cos(alpha),
    l_T = l_MT - l_M cos(alpha) (``pennation`` as in the rigid-tendon functions: constant
    angle by default, ``"constant_width"`` as OpenSim).

    Integration: the equilibrium is a differential-algebraic equation for the fibre length
    (the explicit ODE l_M' = f_v^{-1}(...) inverts force-velocity, see
    :func:`elastic_tendon_fiber_velocity`). It is solved by the implicit second-order
    backward difference formula (BDF2, first step backward Euler) on ``substeps`` steps
    per frame interval: at each step the fibre velocity is
    v = (3 l^{n+1} - 4 l^n + l^{n-1}) / (2 dt) and the equilibrium is solved for l^{n+1}
    by bracketed Newton iterations (residual < 1e-11 F_max). This needs no force-velocity
    inverse, so it stays well posed as activation goes to 0; activation is nevertheless
    raised to ``minimum_activation`` (default 0.01) and interpolated linearly between
    frames; l_MT is interpolated by a cubic spline (Hermite with ``muscle_tendon_velocity``
    in m/s when given). Start: static equilibrium at the first frame
    (:func:`elastic_tendon_equilibrium`). ``periodic=True`` (for a gait cycle): the cycle
    is integrated once more, starting at the first frame from the force equilibrium with
    the fibre velocity the first pass ended with (the same instant of a periodic cycle),
    and this second pass is returned; ``periodicity_gap`` reports how far its end is from
    its start (nonzero when l_MT or a do not close over the cycle). ``max_residual`` (N)
    is the largest force imbalance at the frames.
    """
    from scipy.interpolate import CubicHermiteSpline, CubicSpline

    t = np.asarray(time, float).ravel()
    act = np.atleast_2d(np.asarray(activation, float))
    lmt = np.atleast_2d(np.asarray(muscle_tendon_length, float))
    n_frames = t.size
    if n_frames < 2 or np.any(np.diff(t) <= 0):
        raise DataError("elastic_tendon_states: time must increase, with at least 2 frames")
    if lmt.shape != (n_frames, len(params)):
        raise DataError(f"muscle-tendon lengths have shape {lmt.shape}; expected "
                        f"({n_frames}, {len(params)}) (frames, muscles {', '.join(params.names)})")
    act = np.broadcast_to(act, lmt.shape)
    for label, values in (("activation", act), ("muscle-tendon length", lmt)):
        if not np.all(np.isfinite(values)):
            frame, col = np.argwhere(~np.isfinite(values))[0]
            raise DataError(f"{label} is not finite at frame {frame}, muscle "
                            f"'{params.names[col]}'")
    if np.any((act < -1e-9) | (act > 1 + 1e-9)):
        frame, col = np.argwhere((act < -1e-9) | (act > 1 + 1e-9))[0]
        raise DataError(f"activation {act[frame, col]:.4g} outside 0-1 at frame {frame}, "
                        f"muscle '{params.names[col]}'")
    if int(substeps) < 1:
        raise DataError(f"substeps must be >= 1, got {substeps}")
    act = np.clip(act, minimum_activation, 1.0)
    model = _tendon_model(params, pennation, curves, tendon_strain, tendon_constants,
                          fiber_damping)
    if muscle_tendon_velocity is None:
        spline = CubicSpline(t, lmt, axis=0)
    else:
        vmt = np.asarray(muscle_tendon_velocity, float)
        if vmt.shape != lmt.shape:
            raise DataError(f"muscle-tendon velocities have shape {vmt.shape}; expected "
                            f"{lmt.shape}")
        spline = CubicHermiteSpline(t, lmt, vmt, axis=0)
    k = int(substeps)
    fine_t = np.concatenate([np.linspace(t[i], t[i + 1], k + 1)[:-1]
                             for i in range(n_frames - 1)] + [t[-1:]])
    fine_lmt = spline(fine_t)
    fine_act = np.column_stack([np.interp(fine_t, t, act[:, j]) for j in range(act.shape[1])])
    names = params.names
    scale = model.vmax  # normalized-length rate -> v~: v~ = (dl~/dt) / v_max

    def integrate(start):
        lm = np.empty_like(fine_lmt)
        vm = np.empty_like(fine_lmt)
        lm[0] = start
        for n in range(1, fine_t.size):
            dt = fine_t[n] - fine_t[n - 1]
            if n == 1:
                c0, history = 1.0 / dt, lm[0] / dt
                guess = lm[0]
            else:
                dt_prev = fine_t[n - 1] - fine_t[n - 2]
                # variable-step BDF2: v = c0 l^{n+1} - (c1 l^n - c2 l^{n-1})
                w = dt / dt_prev
                c0 = (1 + 2 * w) / (dt * (1 + w))
                c1 = (1 + w) / dt
                c2 = w * w / (dt * (1 + w))
                history = c1 * lm[n - 1] - c2 * lm[n - 2]
                guess = lm[n - 1] + (lm[n - 1] - lm[n - 2]) * w
            a_n, l_n = fine_act[n], fine_lmt[n]

            def fun(x, c0=c0, history=history, a_n=a_n, l_n=l_n):
                return model.residual(a_n, l_n, x, (c0 * x - history) / scale)

            where = f"t = {fine_t[n]:.4f} s"
            low, high = model.bracket(l_n, names, where)
            lm[n], _ = _solve_decreasing(fun, low, high, guess, names, where)
            vm[n] = c0 * lm[n] - history
        return lm, vm

    first = elastic_tendon_equilibrium(fine_act[0], fine_lmt[0], params, pennation, curves,
                                       tendon_strain, tendon_constants)
    lm, vm = integrate(first)
    # velocity at the first frame: 0 at the static start (the explicit ODE's value there);
    # for a periodic cycle the velocity the previous pass ended with (the same instant)
    vm[0] = 0.0
    if periodic:
        # start again at the first frame in force equilibrium with the fibre velocity the
        # first pass ended with (continuing the cycle; equals its end state when l_MT and
        # a are periodic)
        end_velocity = vm[-1]
        where = "periodic start"
        low, high = model.bracket(fine_lmt[0], names, where)
        start, _ = _solve_decreasing(
            lambda x: model.residual(fine_act[0], fine_lmt[0], x, end_velocity / scale),
            low, high, lm[-1], names, where)
        lm, vm = integrate(start)
        vm[0] = end_velocity
    frames = np.arange(0, fine_t.size, k)
    lm, vm = lm[frames], vm[frames] * model.lopt
    lmt_f = fine_lmt[frames]
    a_f = fine_act[frames]
    v_norm = vm / (model.vmax * model.lopt)
    along, cos_alpha = _fiber_along_tendon(lm, model.lopt, model.alpha, pennation)
    tendon_length = lmt_f - along
    f_t = tendon_force_length(tendon_length / model.lts, model.strain, model.constants)
    f_l, f_v, f_p = model.forces(lm, v_norm)
    fiber = a_f * f_l * f_v + f_p + model.damping * v_norm
    residual = np.abs(f_t - fiber * cos_alpha) * model.fmax
    # fibre velocity along the tendon, and the tendon's velocity
    along_velocity = vm * cos_alpha if pennation == "constant_angle" else vm / cos_alpha
    lmt_velocity = spline(t, 1)
    return ElasticTendonStates(
        time=t, names=list(names), activation=a_f, fiber_length=lm * model.lopt,
        normalized_fiber_length=lm, fiber_velocity=vm, normalized_fiber_velocity=v_norm,
        pennation_angle=np.arccos(np.clip(cos_alpha, -1.0, 1.0)),
        tendon_length=tendon_length, tendon_velocity=lmt_velocity - along_velocity,
        tendon_force=model.fmax * f_t, active_fiber_force=model.fmax * a_f * f_l * f_v,
        passive_fiber_force=model.fmax * f_p, active_force_length_multiplier=f_l,
        force_velocity_multiplier=f_v, max_residual=float(residual.max()),
        periodicity_gap=np.abs(lm[-1] - lm[0]) * model.lopt)
