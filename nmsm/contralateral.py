"""Left-leg muscle activations estimated from the right leg's (dissertation section 4.2.4,
first task): the sample subject has EMG of the right leg only.

1. The calibrated right-leg muscle-tendon properties go to the left leg
   (:func:`transfer_parameters`: ``_r`` -> ``_l``).
2. The right-leg activations are made periodic (:func:`periodic_activations`: the
   end-to-start jump is removed as a linear drift centred on mid-cycle).
3. They are duplicated over two cycles and fitted with a Fourier series of period ``T``
   (:func:`fit_fourier`).
4. The series shifted by half a cycle is the initial left-leg estimate,
   :math:`a^0_i(t) = f_i(t - T/2)`.
5. Per left muscle ``i`` an activation scale factor :math:`s_i`, a time delay
   :math:`d_i` (s) and an aperiodicity term :math:`c_i` (the activation change over the
   cycle, a linear tilt) define

   .. math:: a_i(t) = s_i f_i(t - T/2 - d_i) + c_i (\\tau - 1/2), \\quad \\tau = (t - t_0)/T

   and IPOPT (:func:`estimate_left_activations`) chooses them so that the left-leg muscle
   moments match the left inverse-dynamics moments while the activations change as little
   as possible:

   .. math:: J = \\frac{1}{n_c}\\sum_j
             \\overline{\\left(\\frac{M_j - M^{ID}_j}{\\Delta M}\\right)^2}
             + \\frac{w}{n_m}\\sum_i \\left[\\left(\\frac{s_i - 1}{\\Delta s}\\right)^2
             + \\left(\\frac{d_i}{\\Delta d}\\right)^2
             + \\left(\\frac{c_i}{\\Delta c}\\right)^2\\right]

   subject to :math:`0 \\le a_i(t_k) \\le 1` at every frame. The muscles are rigid-tendon
   Hill muscles (:func:`nmsm.muscle.muscle_tendon_force`), whose tendon force is affine in
   activation, :math:`F = A(t)\\,a + P(t)`.

:func:`sample_left_leg` runs the chain on the sample subject (the whole-right-leg MTP of
:func:`nmsm.samples.whole_leg_setup`, left-leg geometry from OpenSim at the gait cycle's
poses, left-leg inverse-dynamics moments). Units: SI (s, m, N, N m, rad).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .errors import DataError, ModelError, SettingsError
from .muscle import MuscleParameters, muscle_tendon_force

#: Phase name of a saved estimate (``result.json``, :mod:`nmsm.results`).
PHASE = "contralateral"
#: Allowable deviations (the size of a change that costs as much as a 1 N m moment error
#: over the whole cycle): scale factor, delay (s), aperiodicity (activation), moment (N m).
ALLOWABLE = {"scale": 0.15, "delay": 0.05, "aperiodicity": 0.05, "moment": 1.0}
#: Bounds of the design variables.
BOUNDS = {"scale": (0.3, 3.0), "delay": (-0.1, 0.1), "aperiodicity": (-0.3, 0.3)}


def left_name(name: str) -> str:
    """The left-side name of a right-side muscle or coordinate (``soleus_r`` -> ``soleus_l``)."""
    if not str(name).endswith("_r"):
        raise ModelError(f"'{name}' is not a right-side name (no '_r' suffix)")
    return str(name)[:-2] + "_l"


def transfer_parameters(right: MuscleParameters) -> MuscleParameters:
    """The right leg's (calibrated) Hill parameters under the left muscles' names."""
    return MuscleParameters([left_name(n) for n in right.names],
                            **{k: np.array(getattr(right, k), float)
                               for k in MuscleParameters._ARRAYS})


def _cycle(time, what="time"):
    t = np.asarray(time, float).ravel()
    if t.size < 5 or not np.all(np.diff(t) > 0):
        raise DataError(f"{what}: a gait cycle needs at least 5 increasing times, "
                        f"got {t.size} values")
    return t


def periodic_activations(activations) -> np.ndarray:
    """Activations (n_frames, n_muscles) over one cycle whose first and last frames are the
    same instant of the cycle, made periodic: the jump ``a[-1] - a[0]`` is removed as a
    linear drift centred on mid-cycle, ``a - (a[-1] - a[0]) (tau - 1/2)``, then values
    below 0 are set to 0."""
    a = np.asarray(activations, float)
    if a.ndim != 2 or a.shape[0] < 5:
        raise DataError(f"activations of shape {a.shape}: need (n_frames >= 5, n_muscles)")
    tau = np.linspace(0.0, 1.0, a.shape[0])[:, None]
    return np.maximum(a - (a[-1] - a[0]) * (tau - 0.5), 0.0)


@dataclass
class FourierSeries:
    """Per-muscle Fourier series of period ``period`` (s) from ``start`` (s):
    ``coefficients`` (1 + 2K, n_muscles) = mean, cosine terms 1..K, sine terms 1..K."""
    start: float
    period: float
    coefficients: np.ndarray

    @property
    def n_harmonics(self) -> int:
        return (self.coefficients.shape[0] - 1) // 2

    def basis(self, time) -> np.ndarray:
        """(n, 1 + 2K) basis at ``time`` (s)."""
        return fourier_basis(np.asarray(time, float), self.start, self.period,
                             self.n_harmonics)

    def __call__(self, time) -> np.ndarray:
        """Values (n, n_muscles) at ``time`` (s)."""
        return self.basis(time) @ self.coefficients


def fourier_basis(time, start, period, n_harmonics):
    """Basis [1, cos(k w (t - start)), sin(k w (t - start))], w = 2 pi / period; numpy
    arrays or a CasADi column (then a list of 1 + 2K columns)."""
    from .backend import array_module

    xp = array_module(time)
    w = 2 * np.pi / period
    phase = (time - start) * w
    columns = [phase * 0 + 1]
    columns += [xp.cos(k * phase) for k in range(1, n_harmonics + 1)]
    columns += [xp.sin(k * phase) for k in range(1, n_harmonics + 1)]
    if xp is np:
        return np.stack(columns, axis=-1)
    return columns


def fit_fourier(time, activations, n_harmonics=8) -> FourierSeries:
    """Least-squares Fourier series (period = the cycle's duration) of periodic activations
    over one cycle (``time[0]`` and ``time[-1]`` the same instant of the cycle),
    duplicated over two consecutive cycles."""
    t = _cycle(time)
    a = np.asarray(activations, float)
    if a.ndim != 2 or a.shape[0] != t.size:
        raise DataError(f"activations of shape {a.shape} do not match {t.size} times")
    n_harmonics = int(n_harmonics)
    period = float(t[-1] - t[0])
    if not 1 <= n_harmonics <= (2 * (t.size - 1) - 1) // 2:
        raise SettingsError(f"n_harmonics must be in [1, {(2 * (t.size - 1) - 1) // 2}] for "
                            f"{t.size} frames, got {n_harmonics}")
    t2 = np.r_[t[:-1], t[:-1] + period]
    a2 = np.r_[a[:-1], a[:-1]]
    basis = fourier_basis(t2, t[0], period, n_harmonics)
    coefficients, *_ = np.linalg.lstsq(basis, a2, rcond=None)
    return FourierSeries(float(t[0]), period, coefficients)


def initial_left_activations(series: FourierSeries, time) -> np.ndarray:
    """The initial left-leg estimate: the right leg's series half a cycle later."""
    return series(np.asarray(time, float) - 0.5 * series.period)


def shifted_activations(series: FourierSeries, time, scale, delay, aperiodicity):
    """Left-leg activations ``s f(t - T/2 - d) + c (tau - 1/2)`` (n_frames, n_muscles) for
    per-muscle ``scale``, ``delay`` (s) and ``aperiodicity`` (numpy arrays (n_muscles,))."""
    t = np.asarray(time, float)
    scale, delay, aperiodicity = (np.asarray(v, float) for v in (scale, delay, aperiodicity))
    tau = ((t - t[0]) / series.period)[:, None]
    shifted = np.column_stack([
        series.basis(t - 0.5 * series.period - delay[i]) @ series.coefficients[:, i]
        for i in range(series.coefficients.shape[1])])
    return scale * shifted + aperiodicity * (tau - 0.5)


# ------------------------------------------------------------------ the estimate
@dataclass
class LeftLegEstimate:
    """Estimated left-leg activations and how they fit: per muscle ``scale``, ``delay``
    (s), ``aperiodicity``; arrays over ``time``: ``initial_activations`` (half-cycle shift),
    ``activations`` (n, m), ``model_moments``, ``initial_model_moments``,
    ``joint_moments`` (n, c) N m; ``rmse`` / ``initial_rmse`` / ``r_squared``: coordinate ->
    value (N m; -)."""
    muscles: list
    coordinates: list
    time: np.ndarray
    scale: np.ndarray
    delay: np.ndarray
    aperiodicity: np.ndarray
    initial_activations: np.ndarray
    activations: np.ndarray
    model_moments: np.ndarray
    initial_model_moments: np.ndarray
    joint_moments: np.ndarray
    rmse: dict
    initial_rmse: dict
    r_squared: dict
    status: str
    iterations: int
    seconds: float
    info: dict = field(default_factory=dict)

    def parameters_table(self) -> pd.DataFrame:
        """One row per muscle: scale, delay (ms), aperiodicity."""
        return pd.DataFrame({"scale": self.scale, "delay_ms": 1e3 * self.delay,
                             "aperiodicity": self.aperiodicity},
                            index=pd.Index(self.muscles, name="muscle"))

    _ARRAYS = ("time", "scale", "delay", "aperiodicity", "initial_activations", "activations",
               "model_moments", "initial_model_moments", "joint_moments")

    def save(self, folder) -> Path:
        """``activations.sto`` (left-leg activations), ``initialActivations.sto``,
        ``modelMoments.sto``, ``parameters.csv``, ``arrays.npz`` (everything, for
        :meth:`load`), then ``result.json``."""
        from . import io
        from .results import write_arrays, write_metadata
        from .runtime import atomic_write

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        index = pd.Index(self.time, name="time")
        io.write_storage(folder / "activations.sto",
                         pd.DataFrame(self.activations, index=index, columns=self.muscles),
                         name="left-leg activations")
        io.write_storage(folder / "initialActivations.sto",
                         pd.DataFrame(self.initial_activations, index=index,
                                      columns=self.muscles), name="half-cycle shift")
        io.write_storage(folder / "modelMoments.sto",
                         pd.DataFrame(self.model_moments, index=index,
                                      columns=[f"{c}_moment" for c in self.coordinates]),
                         name="left-leg muscle moments")
        with atomic_write(folder / "parameters.csv") as f:
            self.parameters_table().to_csv(f)
        write_arrays(folder / "arrays.npz", {k: getattr(self, k) for k in self._ARRAYS})
        return write_metadata(folder, PHASE, dict(
            muscles=self.muscles, coordinates=self.coordinates, rmse=self.rmse,
            initial_rmse=self.initial_rmse, r_squared=self.r_squared, status=self.status,
            iterations=self.iterations, seconds=self.seconds, info=self.info))

    @classmethod
    def load(cls, folder) -> "LeftLegEstimate":
        """A saved estimate (DataError naming the folder or file when it is not one)."""
        from .results import read_arrays, read_metadata

        meta = read_metadata(folder, PHASE, "left-leg activation estimate")
        arrays = read_arrays(folder, "arrays.npz", "left-leg activation estimate")
        missing = [k for k in cls._ARRAYS if k not in arrays]
        if missing:
            raise DataError(f"left-leg activation estimate lacks {', '.join(missing)}",
                            path=Path(folder) / "arrays.npz")
        return cls(meta["muscles"], meta["coordinates"],
                   **{k: np.asarray(arrays[k], float) for k in cls._ARRAYS[:9]},
                   rmse=meta["rmse"], initial_rmse=meta["initial_rmse"],
                   r_squared=meta["r_squared"], status=meta["status"],
                   iterations=meta["iterations"], seconds=meta["seconds"],
                   info=meta.get("info", {}))


def _rmse(model, measured, coordinates):
    return {c: float(np.sqrt(np.mean((model[:, j] - measured[:, j]) ** 2)))
            for j, c in enumerate(coordinates)}


def _r_squared(model, measured, coordinates):
    out = {}
    for j, c in enumerate(coordinates):
        ss = np.sum((measured[:, j] - measured[:, j].mean()) ** 2)
        out[c] = float(1 - np.sum((model[:, j] - measured[:, j]) ** 2) / ss) if ss > 0 else np.nan
    return out


def estimate_left_activations(time, right_activations, muscle_tendon_lengths, moment_arms,
                              joint_moments, parameters: MuscleParameters, coordinates,
                              muscle_tendon_velocities=None, n_harmonics=8,
                              deviation_weight=1.0, allowable=None, bounds=None,
                              max_iterations=500, tolerance=1e-10) -> LeftLegEstimate:
    """Left-leg activations from the right leg's over one gait cycle (module docstring).

    ``time`` (n,) s, first and last frame the same instant of the cycle (a right heel
    strike to the next); ``right_activations`` (n, m) of the right muscles in the order of
    ``parameters`` (the left muscles' parameters, e.g. :func:`transfer_parameters`);
    left-leg geometry ``muscle_tendon_lengths`` (n, m) m, ``moment_arms`` (n, m, c) m and
    velocities (n, m) m/s (default: their time derivative); ``joint_moments`` (n, c) N m
    the left inverse-dynamics moments of ``coordinates``. ``deviation_weight`` w and
    ``allowable`` (:data:`ALLOWABLE` keys) weigh the cost, ``bounds`` (:data:`BOUNDS` keys)
    bound the variables. Activations are bounded to [0, 1] at every frame; where the
    Fourier fit itself ripples outside (an activation near 0 or 1), that frame's bound is
    widened to the half-cycle shift's value, so the initial estimate is feasible."""
    import casadi as ca

    from . import ipopt

    t = _cycle(time)
    n = t.size
    m = len(parameters)
    coordinates = list(coordinates)
    a_right = np.asarray(right_activations, float)
    lmt = np.asarray(muscle_tendon_lengths, float)
    arms = np.asarray(moment_arms, float)
    measured = np.asarray(joint_moments, float)
    shapes = {"right_activations": (a_right.shape, (n, m)),
              "muscle_tendon_lengths": (lmt.shape, (n, m)),
              "moment_arms": (arms.shape, (n, m, len(coordinates))),
              "joint_moments": (measured.shape, (n, len(coordinates)))}
    for key, (got, want) in shapes.items():
        if got != want:
            raise DataError(f"{key} has shape {got}; expected {want} "
                            f"({n} frames, {m} muscles, {len(coordinates)} coordinates)")
    for key, value in (("right_activations", a_right), ("muscle_tendon_lengths", lmt),
                       ("moment_arms", arms), ("joint_moments", measured)):
        bad = np.argwhere(~np.isfinite(value))
        if bad.size:
            raise DataError(f"{key}: not finite at frame {bad[0][0]} (time {t[bad[0][0]]} s), "
                            f"column {bad[0][1]}")
    vmt = (np.gradient(lmt, t, axis=0) if muscle_tendon_velocities is None
           else np.asarray(muscle_tendon_velocities, float))
    allow = {**ALLOWABLE, **(allowable or {})}
    lim = {**BOUNDS, **(bounds or {})}
    unknown = sorted(set(allow) - set(ALLOWABLE)) + sorted(set(lim) - set(BOUNDS))
    if unknown:
        raise SettingsError(f"unknown allowable/bounds key(s): {', '.join(unknown)}")

    # tendon force affine in activation: F = A a + P
    passive = muscle_tendon_force(np.zeros((n, m)), lmt, vmt, parameters)
    active = muscle_tendon_force(np.ones((n, m)), lmt, vmt, parameters) - passive
    series = fit_fourier(t, periodic_activations(a_right), n_harmonics)
    initial = initial_left_activations(series, t)

    # delayed series by angle addition: f_i(t' - d_i) = basis(t') @ C_i(d_i), with
    # C_i = [a_0, A_h cos(h w d) - B_h sin(h w d), A_h sin(h w d) + B_h cos(h w d)]
    # (MX matrix products keep the graph small for dozens of muscles)
    s, d, c = (ca.MX.sym(k, m) for k in ("s", "d", "c"))
    K, w = series.n_harmonics, 2 * np.pi / series.period
    A, B = series.coefficients[1:K + 1], series.coefficients[K + 1:]
    cos_rows, sin_rows = [], []
    for h in range(1, K + 1):
        ch, sh = ca.cos(h * w * d).T, ca.sin(h * w * d).T        # (1, m)
        a_h, b_h = ca.DM(A[h - 1][None, :]), ca.DM(B[h - 1][None, :])
        cos_rows.append(a_h * ch - b_h * sh)
        sin_rows.append(a_h * sh + b_h * ch)
    C = ca.vertcat(ca.DM(series.coefficients[:1]), *cos_rows, *sin_rows)   # (1 + 2K, m)
    basis = ca.DM(series.basis(t - 0.5 * series.period))                  # (n, 1 + 2K)
    tau = ca.DM((t - t[0]) / series.period - 0.5)
    a = ca.mtimes(basis, C) * ca.repmat(s.T, n, 1) + ca.mtimes(tau, c.T)  # (n, m)
    force = ca.DM(active) * a + ca.DM(passive)
    moment_cost = 0
    for j in range(len(coordinates)):
        error = (ca.sum2(force * ca.DM(arms[:, :, j])) - ca.DM(measured[:, j])) / allow["moment"]
        moment_cost += ca.sumsqr(error) / n
    moment_cost /= len(coordinates)
    deviation = (ca.sumsqr((s - 1) / allow["scale"]) + ca.sumsqr(d / allow["delay"])
                 + ca.sumsqr(c / allow["aperiodicity"])) / m
    x = ca.vertcat(s, d, c)
    nlp = {"x": x, "f": moment_cost + float(deviation_weight) * deviation,
           "g": ca.vec(a)}
    solver = ipopt.nlp_solver("left_leg_activations", nlp, max_iterations=max_iterations,
                              tolerance=tolerance)
    lbx = np.r_[np.full(m, lim["scale"][0]), np.full(m, lim["delay"][0]),
                np.full(m, lim["aperiodicity"][0])]
    ubx = np.r_[np.full(m, lim["scale"][1]), np.full(m, lim["delay"][1]),
                np.full(m, lim["aperiodicity"][1])]
    x0 = np.r_[np.ones(m), np.zeros(m), np.zeros(m)]
    # the initial estimate must be feasible: clip the Fourier fit's ripple below 0 / above 1
    g_lower = np.minimum(0.0, initial.ravel(order="F"))
    g_upper = np.maximum(1.0, initial.ravel(order="F"))
    solution = ipopt.check(ipopt.solve(solver, x0=x0, lbx=lbx, ubx=ubx, lbg=g_lower,
                                       ubg=g_upper), "left-leg activation estimate")
    scale, delay, aperiodicity = np.split(solution.x, 3)
    activations = shifted_activations(series, t, scale, delay, aperiodicity)

    def moments(act):
        return np.einsum("nm,nmc->nc", active * act + passive, arms)

    model = moments(activations)
    initial_model = moments(initial)
    return LeftLegEstimate(
        list(parameters.names), coordinates, t, scale, delay, aperiodicity, initial,
        activations, model, initial_model, measured, _rmse(model, measured, coordinates),
        _rmse(initial_model, measured, coordinates),
        _r_squared(model, measured, coordinates), solution.status, solution.iterations,
        solution.seconds, dict(n_harmonics=series.n_harmonics,
                               deviation_weight=float(deviation_weight), allowable=allow,
                               bounds={k: list(v) for k, v in lim.items()},
                               objective=solution.objective))


# ------------------------------------------------------------------ the sample subject
def left_leg_from_mtp(mtp_result, right_parameters: MuscleParameters, model_path=None,
                      n_harmonics=8, deviation_weight=1.0, joint_moments=None,
                      **options) -> LeftLegEstimate:
    """The left-leg estimate from a right-leg MTP result (:class:`nmsm.mtp.MTPResult`;
    ``right_parameters`` the model's parameters of its muscles, completed by the
    calibrated ones) on the sample's gait cycle: the left muscles take the calibrated
    parameters, their lengths and moment arms come from OpenSim (``model_path``, default
    ``UF_Subject_3_Scaled.osim``) at the cycle's poses (``IKData/gait_1.sto``), the left
    inverse-dynamics moments (``IDData/gait_1.sto``, or ``joint_moments``: a DataFrame
    with a ``<coordinate>_moment`` column per left coordinate on the result's time) of the
    mirrored coordinates are matched. ``options`` go to :func:`estimate_left_activations`."""
    from .datasets import uf_subject_3

    root = uf_subject_3()
    model_path = Path(model_path or root / "models" / "UF_Subject_3_Scaled.osim")
    time = np.asarray(mtp_result.time, float)
    left_parameters = transfer_parameters(mtp_result.muscle_parameters(right_parameters))
    left_coordinates = [left_name(c) for c in mtp_result.coordinates]
    lengths, arms, measured = sample_cycle_geometry(model_path, left_parameters.names,
                                                    left_coordinates, time, joint_moments)
    return estimate_left_activations(
        time, np.clip(mtp_result.activations, 0.0, 1.0), lengths, arms, measured,
        left_parameters, left_coordinates, n_harmonics=n_harmonics,
        deviation_weight=deviation_weight, **options)


def sample_cycle_geometry(model_path, muscle_names, coordinates, time, joint_moments=None):
    """The sample's gait cycle (gait_1) on ``model_path`` at the frames ``time`` (s):
    muscle-tendon lengths (frames, muscles) and moment arms (frames, muscles, coordinates)
    in m from OpenSim at the IK poses, and the inverse-dynamics moments of ``coordinates``
    (``IDData/gait_1.sto``, or ``joint_moments``: a DataFrame with a ``<coordinate>_moment``
    column each) as a DataFrame, N m."""
    from . import io
    from .datasets import uf_subject_3
    from .model import Model

    root = uf_subject_3()
    model = Model.load(model_path)
    ik_path = root / "preprocessed" / "IKData" / "gait_1.sto"
    kinematics = io.on_frames(io.read_storage(ik_path, model=str(model_path),
                                              to_radians=True), time, ik_path)
    lengths, arms = model.muscle_geometry(model.poses(kinematics), list(muscle_names),
                                          list(coordinates))
    id_path = root / "preprocessed" / "IDData" / "gait_1.sto"
    if joint_moments is None:
        joint_moments = io.read_storage(id_path)
    else:
        id_path = "joint_moments"
    measured = io.pick_columns(io.on_frames(joint_moments, time, id_path), list(coordinates),
                               id_path, suffixes=("_moment",))
    return lengths, arms, measured


def sample_left_leg(n_samples=400, max_degree=4, mtp_iterations=25, n_harmonics=8,
                    deviation_weight=1.0, model_path=None) -> tuple:
    """The sample subject's left-leg estimate: the whole-right-leg EMG-driven MTP
    (:func:`nmsm.samples.whole_leg_setup` on a surrogate of ``n_samples`` poses, degree
    ``max_degree``, ``mtp_iterations``; chapter 9's set-up) gives the calibrated
    parameters and activations of the 43 right-leg muscles, then
    :func:`left_leg_from_mtp` on the six left-leg coordinates.

    Returns ``(LeftLegEstimate, MTPResult)``."""
    from . import io, mtp, samples
    from .datasets import uf_subject_3
    from .surrogate import fit_surrogate

    root = uf_subject_3()
    model_path = Path(model_path or root / "models" / "UF_Subject_3_Scaled.osim")
    right = list(mtp.read_osim_groups(model_path)["right_leg"])
    ik = io.read_storage(root / "preprocessed" / "IKData" / "gait_1.sto",
                         model=str(model_path), to_radians=True)
    surrogate = fit_surrogate(model_path, right, list(samples.WHOLE_LEG_COORDINATES), ik,
                              n_samples=n_samples, max_degree=max_degree, show_progress=False)
    setup = samples.whole_leg_setup(model_path, root / "preprocessed", surrogate, ik,
                                    max_iterations=mtp_iterations, residual_excitations=False)
    result = mtp.personalize(setup.trial, setup.params, setup.emg_map, setup.options,
                             progress=False)
    estimate = left_leg_from_mtp(result, setup.params, model_path, n_harmonics,
                                 deviation_weight)
    return estimate, result
