"""Static optimization: muscle activations that reproduce inverse-dynamics joint moments.

For a rigid tendon at known kinematics the moment of muscle i about coordinate j is affine
in its activation (the rigid-tendon Hill model of :mod:`nmsm.muscle`):

.. math:: M_j = \\sum_i r_{ij} F^{max}_i \\cos\\alpha_i (a_i f_l f_v + f_p) = \\sum_i A_{ji} a_i + b_j

so each frame is the quadratic program

.. math:: \\min_{a, r} \\sum_i a_i^2 + \\sum_j (r_j / r^{opt}_j)^2
   \\quad \\text{s.t.} \\quad A a + b + r = M^{ID},\\ 0 \\le a_i \\le 1

with reserve actuators r (``reserve_optimal_moment`` r_opt, N m: small values make
reserves expensive, so they stay ~0 where the muscles can produce the moments and take the
deficit where they cannot). A and b come from :func:`nmsm.muscle.muscle_tendon_force`
evaluated at a = 1 and a = 0, so the problem uses exactly the muscle model of the rest of
the library; geometry (muscle-tendon lengths, velocities, moment arms) is an input (from
OpenSim's MuscleAnalysis or the surrogate model).

The QP is solved exactly by a semi-smooth Newton method on its dual: with a diagonal
objective and box bounds, the primal minimizer for multipliers λ is
x(λ) = clip(H⁻¹ Cᵀ λ, lb, ub), and the dual is a concave, piecewise-quadratic function
of λ whose Newton steps identify the active bounds in a few iterations.
:func:`solve_with_qpoases` solves the same problems with a generic QP solver (qpOASES
through CasADi) for comparison. (SciPy's SLSQP was tried first: with reserve weights of
1e4 its line search stalls on infeasible frames.)

With **elastic tendons** (:func:`elastic_static_optimization`) the fibre length carries the
loading history, so the frames are coupled: one nonlinear program over the whole trial
(activations, normalized tendon forces as the state, reserves; the tendon-fibre force
balance of :func:`nmsm.muscle.elastic_tendon_states` at every frame, fibre velocity from
periodic second-order backward differences of the tendon stretch), solved by IPOPT with
exact derivatives from CasADi.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from . import muscle
from .errors import DataError, SolverError


def moment_model(muscle_tendon_length, muscle_tendon_velocity, moment_arms,
                 params: muscle.MuscleParameters):
    """Per-frame affine map activation -> moments: ``A`` (frames, coords, muscles) and
    ``b`` (frames, coords), N m; moment = A a + b."""
    lmt = np.atleast_2d(np.asarray(muscle_tendon_length, float))
    vmt = np.atleast_2d(np.asarray(muscle_tendon_velocity, float))
    arms = np.asarray(moment_arms, float)
    n_frames, n_muscles = lmt.shape
    if vmt.shape != lmt.shape or arms.shape[:2] != lmt.shape:
        raise DataError(f"geometry shapes disagree: lengths {lmt.shape}, velocities "
                        f"{vmt.shape}, moment arms {arms.shape} (need frames x muscles x coords)")
    if n_muscles != len(params):
        raise DataError(f"geometry has {n_muscles} muscles, parameters {len(params)}")
    f0 = muscle.muscle_tendon_force(np.zeros_like(lmt), lmt, vmt, params)
    f1 = muscle.muscle_tendon_force(np.ones_like(lmt), lmt, vmt, params)
    a_map = np.einsum("fm,fmc->fcm", f1 - f0, arms)
    b = np.einsum("fm,fmc->fc", f0, arms)
    return a_map, b


def _solve_box_qp(h, c, d, lb, ub, tol=1e-11, max_iter=100):
    """min 0.5 xᵀ diag(h) x  s.t.  C x = d, lb <= x <= ub (h > 0), by dual semi-smooth Newton."""
    lam = np.zeros(c.shape[0])

    def primal(lam):
        return np.clip(c.T @ lam / h, lb, ub)

    def dual(lam, x):  # L(x(λ), λ) = 0.5 xᵀHx - λᵀ(Cx - d), concave in λ
        return 0.5 * np.sum(h * x * x) - lam @ (c @ x - d)

    x = primal(lam)
    for _ in range(max_iter):
        grad = d - c @ x  # gradient of the dual
        if np.max(np.abs(grad)) < tol * max(1.0, np.max(np.abs(d))):
            return x
        unclipped = c.T @ lam / h
        # variables exactly at a bound (every activation at λ = 0) sit on a kink of the
        # dual; counting them free keeps the generalized Hessian well conditioned (counting
        # them clipped leaves only the cheap reserves and a step ~1e4 times too long)
        free = (unclipped >= lb) & (unclipped <= ub)
        cf = c[:, free]
        hess = cf @ (cf.T / h[free][:, None])
        step = np.linalg.solve(hess, grad)
        value = dual(lam, x)
        t = 1.0
        while True:  # backtrack until the concave dual increases (it must for small t)
            trial = lam + t * step
            xt = primal(trial)
            if dual(trial, xt) >= value - 1e-14 * max(1.0, abs(value)):
                break
            t *= 0.5
            if t < 1e-20:
                raise SolverError("static optimization QP: no ascent step on the dual "
                                  f"(residual {np.max(np.abs(grad)):.3g} N m)")
        lam, x = trial, xt
    if np.max(np.abs(d - c @ x)) > 1e-6:
        raise SolverError(f"static optimization QP did not converge (residual "
                          f"{np.max(np.abs(d - c @ x)):.3g} N m)")
    return x


@dataclass
class StaticOptimizationResult:
    """Activations (frames, muscles), reserve moments and muscle moments (frames, coords)."""

    time: np.ndarray
    muscle_names: list
    coordinate_names: list
    activation: np.ndarray
    reserve_moment: np.ndarray  #: N m
    muscle_moment: np.ndarray  #: N m, moment of the muscles alone
    target_moment: np.ndarray  #: N m (inverse dynamics)
    muscle_force: np.ndarray  #: N, tendon force

    @property
    def moment_error(self):
        """Muscle moment minus inverse-dynamics moment (N m) = -reserve."""
        return self.muscle_moment - self.target_moment

    def table(self):
        import pandas as pd

        df = pd.DataFrame(self.activation, index=pd.Index(self.time, name="time"),
                          columns=self.muscle_names)
        for j, c in enumerate(self.coordinate_names):
            df[f"{c}_reserve"] = self.reserve_moment[:, j]
        return df

    def save(self, folder) -> Path:
        """Write ``activations.sto`` (activations and reserve moments), ``moments.sto``
        (muscle and inverse-dynamics moments), ``forces.sto`` and ``static_optimization.json``
        (summary) into ``folder``, each atomically."""
        import pandas as pd

        from . import io
        from .runtime import write_json

        folder = Path(folder)
        index = pd.Index(self.time, name="time")
        io.write_storage(folder / "activations.sto", self.table(), name="activations")
        moments = pd.DataFrame(self.muscle_moment, index=index,
                               columns=[f"{c}_muscle_moment" for c in self.coordinate_names])
        for j, c in enumerate(self.coordinate_names):
            moments[f"{c}_inverse_dynamics_moment"] = self.target_moment[:, j]
        io.write_storage(folder / "moments.sto", moments, name="moments")
        io.write_storage(folder / "forces.sto",
                         pd.DataFrame(self.muscle_force, index=index, columns=self.muscle_names),
                         name="muscle_forces")
        write_json(folder / "static_optimization.json", {
            "muscles": self.muscle_names, "coordinates": self.coordinate_names,
            "max_abs_reserve_moment": np.abs(self.reserve_moment).max(axis=0),
            "frames_with_reserve_above_1e-3": int((np.abs(self.reserve_moment) > 1e-3)
                                                  .any(axis=1).sum())})
        return folder

    @classmethod
    def load(cls, folder) -> "StaticOptimizationResult":
        """Read a result written by :meth:`save`."""
        import json

        from . import io

        folder = Path(folder)
        meta_path = folder / "static_optimization.json"
        if not meta_path.is_file():
            raise DataError("static optimization summary not found", path=meta_path)
        meta = json.loads(meta_path.read_text())
        acts = io.read_storage(folder / "activations.sto")
        moments = io.read_storage(folder / "moments.sto")
        forces = io.read_storage(folder / "forces.sto")
        muscles, coords = meta["muscles"], meta["coordinates"]
        return cls(acts.index.to_numpy(), muscles, coords, acts[muscles].to_numpy(),
                   acts[[f"{c}_reserve" for c in coords]].to_numpy(),
                   moments[[f"{c}_muscle_moment" for c in coords]].to_numpy(),
                   moments[[f"{c}_inverse_dynamics_moment" for c in coords]].to_numpy(),
                   forces[muscles].to_numpy())


def static_optimization(time, muscle_tendon_length, muscle_tendon_velocity, moment_arms,
                        inverse_dynamics_moments, params: muscle.MuscleParameters,
                        coordinate_names=None, reserve_optimal_moment=0.01,
                        activation_bounds=(0.0, 1.0)) -> StaticOptimizationResult:
    """Per-frame static optimization (see the module docstring).

    ``moment_arms`` (frames, muscles, coords) in m; ``inverse_dynamics_moments`` (frames,
    coords) in N m; ``reserve_optimal_moment`` (N m, scalar or one per coordinate).
    """
    time = np.asarray(time, float)
    target = np.atleast_2d(np.asarray(inverse_dynamics_moments, float))
    a_map, b = moment_model(muscle_tendon_length, muscle_tendon_velocity, moment_arms, params)
    n_frames, n_coords, n_muscles = a_map.shape
    if target.shape != (n_frames, n_coords) or time.shape != (n_frames,):
        raise DataError(f"inverse-dynamics moments {target.shape} / time {time.shape} do not "
                        f"match the geometry ({n_frames} frames, {n_coords} coordinates)")
    bad = ~np.isfinite(target)
    if bad.any():
        f, j = np.argwhere(bad)[0]
        raise DataError(f"inverse-dynamics moment is not finite at frame {f}, coordinate {j}")
    r_opt = np.broadcast_to(np.asarray(reserve_optimal_moment, float), (n_coords,))
    h = np.concatenate([np.full(n_muscles, 2.0), 2.0 / r_opt ** 2])
    lb = np.concatenate([np.full(n_muscles, activation_bounds[0]), np.full(n_coords, -np.inf)])
    ub = np.concatenate([np.full(n_muscles, activation_bounds[1]), np.full(n_coords, np.inf)])
    activation = np.zeros((n_frames, n_muscles))
    reserve = np.zeros((n_frames, n_coords))
    for k in range(n_frames):
        c = np.hstack([a_map[k], np.eye(n_coords)])
        x = _solve_box_qp(h, c, target[k] - b[k], lb, ub)
        activation[k], reserve[k] = x[:n_muscles], x[n_muscles:]
    lmt = np.atleast_2d(np.asarray(muscle_tendon_length, float))
    forces = muscle.muscle_tendon_force(activation, lmt,
                                        np.atleast_2d(np.asarray(muscle_tendon_velocity, float)),
                                        params)
    moments = muscle.muscle_moments(forces, moment_arms)
    names = list(coordinate_names) if coordinate_names is not None else [
        f"coordinate_{j}" for j in range(n_coords)]
    return StaticOptimizationResult(time, list(params.names), names, activation, reserve,
                                    moments, target, forces)


def solve_with_qpoases(a_map, b, target, reserve_optimal_moment=0.01,
                       activation_bounds=(0.0, 1.0)):
    """The same per-frame QPs solved by a generic QP solver (qpOASES through CasADi's
    ``conic`` interface), for comparison with :func:`static_optimization`.

    ``a_map`` (frames, coords, muscles), ``b`` and ``target`` (frames, coords).
    Returns (activation (frames, muscles), reserve (frames, coords)).
    """
    import casadi as ca

    n_frames, n_coords, n_muscles = a_map.shape
    r_opt = np.broadcast_to(np.asarray(reserve_optimal_moment, float), (n_coords,))
    h = np.diag(np.concatenate([np.full(n_muscles, 2.0), 2.0 / r_opt ** 2]))
    solver = ca.conic("so_qp", "qpoases",
                      {"h": ca.DM(h).sparsity(),
                       "a": ca.DM(np.ones((n_coords, n_muscles + n_coords))).sparsity()},
                      {"printLevel": "none", "error_on_fail": True})
    lbx = np.concatenate([np.full(n_muscles, activation_bounds[0]), np.full(n_coords, -np.inf)])
    ubx = np.concatenate([np.full(n_muscles, activation_bounds[1]), np.full(n_coords, np.inf)])
    x = np.zeros((n_frames, n_muscles + n_coords))
    for k in range(n_frames):
        rhs = target[k] - b[k]
        sol = solver(h=h, g=np.zeros(n_muscles + n_coords),
                     a=np.hstack([a_map[k], np.eye(n_coords)]), lba=rhs, uba=rhs,
                     lbx=lbx, ubx=ubx)
        x[k] = np.asarray(sol["x"]).ravel()
    return x[:, :n_muscles], x[:, n_muscles:]


def read_muscle_analysis(folder, trial, coordinate_names, muscle_names=None):
    """Geometry written by OpenSim's MuscleAnalysis for ``trial`` in ``folder``:
    ``<trial>_Length.sto``, ``<trial>_Velocity.sto`` and ``<trial>_MomentArm_<coordinate>.sto``.

    Returns (time (frames,), muscle names, lengths (frames, muscles) m, velocities
    (frames, muscles) m/s, moment arms (frames, muscles, coordinates) m).
    """
    from . import io

    folder = Path(folder)
    lengths = io.read_storage(folder / f"{trial}_Length.sto")
    names = list(lengths.columns) if muscle_names is None else list(muscle_names)
    missing = [m for m in names if m not in lengths.columns]
    if missing:
        raise DataError(f"no column for muscle(s) {missing}", path=folder / f"{trial}_Length.sto")
    tables = [io.read_storage(folder / f"{trial}_Velocity.sto")] + [
        io.read_storage(folder / f"{trial}_MomentArm_{c}.sto") for c in coordinate_names]
    for table, label in zip(tables, ["Velocity"] + [f"MomentArm_{c}" for c in coordinate_names]):
        if len(table) != len(lengths) or not np.allclose(table.index, lengths.index):
            raise DataError("time column differs from the Length file",
                            path=folder / f"{trial}_{label}.sto")
        absent = [m for m in names if m not in table.columns]
        if absent:
            raise DataError(f"no column for muscle(s) {absent}", path=folder / f"{trial}_{label}.sto")
    arms = np.stack([t[names].to_numpy() for t in tables[1:]], axis=2)
    return (lengths.index.to_numpy(), names, lengths[names].to_numpy(),
            tables[0][names].to_numpy(), arms)


def read_osimx_parameters(path, generic: muscle.MuscleParameters) -> muscle.MuscleParameters:
    """Muscle parameters calibrated by the reference pipeline's muscle-tendon
    personalization, read from its ``.osimx`` file (``RCNLMuscle`` entries with
    ``optimal_fiber_length``, ``tendon_slack_length``, ``max_isometric_force``); muscles or
    values missing from the file keep those of ``generic``."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise DataError(f"cannot read the .osimx file: {exc}", path=path) from None
    values = {k: getattr(generic, k).copy() for k in
              ("optimal_fiber_length", "tendon_slack_length", "max_isometric_force")}
    index = {n: i for i, n in enumerate(generic.names)}
    found = 0
    for element in root.iter("RCNLMuscle"):
        name = element.get("name")
        if name not in index:
            continue
        found += 1
        for key in values:
            child = element.find(key)
            if child is not None and child.text and child.text.strip():
                try:
                    values[key][index[name]] = float(child.text)
                except ValueError:
                    raise DataError(f"muscle '{name}': {key} '{child.text}' is not a number",
                                    path=path) from None
    if found == 0:
        raise DataError("no RCNLMuscle of the model's muscles found", path=path)
    return replace(generic, names=list(generic.names), **values)


# ------------------------------------------------------------------ elastic tendons
_IPOPT_SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


@dataclass
class ElasticStaticOptimizationResult(StaticOptimizationResult):
    """:class:`StaticOptimizationResult` of :func:`elastic_static_optimization` plus the
    fibre states of the elastic-tendon muscles, arrays (frames, muscles):
    ``normalized_fiber_length`` l_M / l_opt, ``fiber_velocity`` (m/s along the fibre,
    negative = shortening), ``normalized_fiber_velocity`` v_M / (v_max l_opt),
    ``tendon_force`` (N, = ``muscle_force``), ``fiber_states`` (the same and the other
    fibre and tendon states as :class:`nmsm.muscle.ElasticTendonStates`, e.g. for
    :func:`nmsm.metabolics.fiber_and_tendon_work`), and the solver's record: IPOPT
    ``solver_status``, ``iterations``, ``solve_seconds`` (wall time of IPOPT), and
    ``max_equilibrium_residual`` (N, largest tendon-fibre force imbalance)."""

    normalized_fiber_length: np.ndarray
    fiber_velocity: np.ndarray
    normalized_fiber_velocity: np.ndarray
    tendon_force: np.ndarray
    solver_status: str
    iterations: int
    solve_seconds: float
    max_equilibrium_residual: float
    fiber_states: muscle.ElasticTendonStates  #: every fibre and tendon state (energy models)

    def save(self, folder) -> Path:
        """Files of :meth:`StaticOptimizationResult.save` plus ``fiber_states.sto``
        (``<muscle>_normalized_fiber_length`` and ``<muscle>_fiber_velocity`` in m/s)."""
        import pandas as pd

        from . import io

        folder = super().save(folder)
        table = pd.DataFrame(index=pd.Index(self.time, name="time"))
        for j, name in enumerate(self.muscle_names):
            table[f"{name}_normalized_fiber_length"] = self.normalized_fiber_length[:, j]
            table[f"{name}_fiber_velocity"] = self.fiber_velocity[:, j]
        io.write_storage(folder / "fiber_states.sto", table, name="fiber_states")
        return folder


def frame_difference_matrix(n_frames, time_step, periodic=True):
    """Matrix D (n_frames, n_frames) of the derivative on uniformly spaced frames (1/s).

    Periodic (``periodic=True``, a gait cycle whose last frame n-1 is the same instant as
    the first one a period later, period = (n_frames - 1) ``time_step``): second-order
    backward differences (BDF2) x'_k = (3 x_k - 4 x_{k-1} + x_{k-2}) / (2 dt) at every
    frame on the cycle of n-1 instants, whose first instant takes the mean
    (x_0 + x_{n-1}) / 2 wherever it is a *previous* value (frames 1 and 2); frames 0 and
    n-1 both use the history x_{n-2}, x_{n-3}. So the first and the last frame enter
    alike (equal when the data close over the cycle) and data that do not quite close
    (measured cycles) still get a difference at every frame. Not periodic: the
    second-order one-sided forward difference (-3 x_0 + 4 x_1 - x_2) / (2 dt) at frame 0,
    the central difference at frame 1, BDF2 after. Both are exact for quadratic
    polynomials (periodic: away from the wrap)."""
    n = int(n_frames)
    dt = float(time_step)
    if n < 4 or dt <= 0:
        raise DataError(f"the fibre-velocity differences need at least 4 uniformly spaced "
                        f"frames (got {n} frames, step {dt} s)")
    d = np.zeros((n, n))
    for k in range(2, n):
        d[k, [k, k - 1, k - 2]] = (3.0, -4.0, 1.0)
    if periodic:
        d[0, [0, n - 2, n - 3]] = (3.0, -4.0, 1.0)
        d[1] = 0.0
        d[1, [1, 0, n - 1, n - 2]] = (3.0, -2.0, -2.0, 1.0)
        d[2, [0, n - 1]] = (0.5, 0.5)
    else:
        d[0, [0, 1, 2]] = (-3.0, 4.0, -1.0)
        d[1, [0, 2]] = (-1.0, 1.0)
    return d / (2.0 * dt)


def elastic_static_optimization(time, muscle_tendon_length, muscle_tendon_velocity, moment_arms,
                                inverse_dynamics_moments, params: muscle.MuscleParameters,
                                coordinate_names=None, reserve_optimal_moment=0.01,
                                periodic=True,
                                tendon_strain=muscle.TENDON_STRAIN_AT_ONE_NORM_FORCE,
                                tendon_constants=muscle.TENDON_CURVE,
                                minimum_activation=0.0, max_iterations=500, tolerance=1e-8, initial_guess=None,
                                logger=None, verbose=False) -> ElasticStaticOptimizationResult:
    """Static optimization with **elastic tendons**: one trajectory NLP over all frames.

    Muscle model: that of :func:`nmsm.muscle.elastic_tendon_states` (MeyerFregly2016
    curves, pennation angle held at its value at optimal length, De Groote-Fregly tendon
    curve :func:`nmsm.muscle.tendon_force_length` with ``tendon_strain`` at F_max and
    ``tendon_constants``, no fibre damping). Unknowns per frame k and muscle i: activation
    a in [``minimum_activation``, 1] (default 0, the bounds of :func:`static_optimization`;
    a = 0 is well posed here because the force-velocity curve is never inverted, unlike
    the integrator's explicit ODE), normalized tendon force F~ (the state), and one
    reserve moment per coordinate. The state is the tendon force, not the fibre length,
    because it stays O(1) and well scaled for any tendon stiffness: the fibre length
    follows explicitly, l~_M = (l_MT - l_Ts f_T^{-1}(F~)) / (l_opt cos alpha_o), whereas
    with the fibre length as state a stiff tendon turns tiny length errors into huge force
    errors (and the rigid limit is singular). Fibre velocity along the tendon:
    v_MT - l_Ts D l~_T with l~_T = f_T^{-1}(F~) and D the frame differences of
    :func:`frame_difference_matrix` (periodic BDF2 when ``periodic``, uniform time
    needed), so only the tendon's stretch rate is discretized and the rigid-tendon
    velocity v_MT (``muscle_tendon_velocity``, m/s) enters exactly; v~ = v / (cos alpha_o
    v_max l_opt).

    Constraints: F~ = (a f_l(l~_M) f_v(v~) + f_p(l~_M)) cos alpha_o at every frame (units of
    F_max) and sum_i r_ij F_max,i F~_i + reserve_j = M^ID_j (N m). Objective: sum over frames
    of sum_i a_i^2 + sum_j (reserve_j / ``reserve_optimal_moment``)^2, the per-frame cost of
    :func:`static_optimization` summed. Solved by IPOPT (MUMPS, exact Hessian from CasADi),
    started from the rigid-tendon :func:`static_optimization` (activations, reserves, its
    tendon forces) unless ``initial_guess`` (activation, normalized tendon force) is given.
    Raises :class:`SolverError` with IPOPT's status when it fails; ``logger`` gets the
    status, iterations and time.
    """
    import time as _time

    import casadi as ca

    t = np.asarray(time, float).ravel()
    lmt = np.atleast_2d(np.asarray(muscle_tendon_length, float))
    vmt = np.atleast_2d(np.asarray(muscle_tendon_velocity, float))
    arms = np.asarray(moment_arms, float)
    target = np.atleast_2d(np.asarray(inverse_dynamics_moments, float))
    names = list(params.names)
    n_frames, n_muscles = lmt.shape
    if n_muscles != len(names):
        raise DataError(f"geometry has {n_muscles} muscles, parameters {len(names)}")
    if (vmt.shape != lmt.shape or arms.ndim != 3 or arms.shape[:2] != lmt.shape
            or t.shape != (n_frames,) or target.shape != (n_frames, arms.shape[2])):
        raise DataError(f"shapes disagree: time {t.shape}, lengths {lmt.shape}, velocities "
                        f"{vmt.shape}, moment arms {arms.shape}, moments {target.shape} (need "
                        "frames; frames x muscles; frames x muscles x coordinates; frames x "
                        "coordinates)")
    n_coords = arms.shape[2]
    coords = list(coordinate_names) if coordinate_names is not None else [
        f"coordinate_{j}" for j in range(n_coords)]
    if len(coords) != n_coords:
        raise DataError(f"{len(coords)} coordinate names for {n_coords} coordinates")
    for label, values in (("muscle-tendon length", lmt), ("muscle-tendon velocity", vmt),
                          ("moment arm", arms)):
        bad = ~np.isfinite(values)
        if bad.any():
            where = np.argwhere(bad)[0]
            raise DataError(f"{label} is not finite at frame {where[0]}, muscle "
                            f"'{names[where[1]]}'")
    if not np.isfinite(target).all():
        f, j = np.argwhere(~np.isfinite(target))[0]
        raise DataError(f"inverse-dynamics moment is not finite at frame {f}, coordinate "
                        f"'{coords[j]}'")
    steps = np.diff(t)
    if n_frames < 4 or np.any(steps <= 0) or not np.allclose(steps, steps[0], rtol=1e-6,
                                                               atol=1e-12):
        raise DataError("elastic static optimization needs at least 4 uniformly spaced, "
                        "increasing times")
    if not 0.0 <= minimum_activation < 1.0:
        raise DataError(f"minimum_activation must be in [0, 1), got {minimum_activation}")
    c3 = float(tendon_constants[2])
    fmax = np.asarray(params.max_isometric_force, float)
    lopt = np.asarray(params.optimal_fiber_length, float)
    lts = np.asarray(params.tendon_slack_length, float)
    cos_alpha = np.cos(np.asarray(params.pennation_angle_at_optimal, float))
    vmax = np.asarray(params.max_contraction_velocity, float)
    short = lmt <= lts[None, :]
    if short.any():
        f, j = np.argwhere(short)[0]
        raise DataError(f"muscle '{names[j]}', frame {f}: muscle-tendon length "
                        f"{lmt[f, j]:.4g} m is not longer than its tendon slack length "
                        f"({lts[j]:.4g} m)")
    r_opt = np.broadcast_to(np.asarray(reserve_optimal_moment, float), (n_coords,))
    if np.any(r_opt <= 0):
        raise DataError("reserve_optimal_moment must be > 0")
    force_bounds = (-0.5 * c3, 5.0)

    # --- initial guess: rigid-tendon static optimization
    if initial_guess is None:
        rigid = static_optimization(t, lmt, vmt, arms, target, params, coords, r_opt,
                                    activation_bounds=(minimum_activation, 1.0))
        a0 = rigid.activation
        f0 = np.clip(rigid.muscle_force / fmax, force_bounds[0] + 0.05, force_bounds[1] - 0.5)
        r0 = rigid.reserve_moment
    else:
        a0, f0 = (np.broadcast_to(np.asarray(v, float), lmt.shape) for v in initial_guess)
        a0 = np.clip(a0, minimum_activation, 1.0)
        f0 = np.clip(f0, force_bounds[0] + 0.05, force_bounds[1] - 0.5)
        r0 = target - muscle.muscle_moments(f0 * fmax, arms)

    # --- the NLP (matrices frames x muscles; CasADi SX for an exact sparse Hessian: on the
    # whole leg (~9000 unknowns) building it takes ~5 s, IPOPT then ~60 ms per iteration;
    # MX builds in 0.1 s but iterates twice as slowly)
    tile = lambda p: ca.DM(np.broadcast_to(p, lmt.shape))  # noqa: E731
    act = ca.SX.sym("activation", n_frames, n_muscles)
    force = ca.SX.sym("normalized_tendon_force", n_frames, n_muscles)
    reserve = ca.SX.sym("reserve", n_frames, n_coords)
    diff = ca.DM(frame_difference_matrix(n_frames, steps[0], periodic))
    diff = ca.DM(ca.sparsify(diff))
    tendon = muscle.tendon_length_from_force(force, tendon_strain, tendon_constants)
    lm = (ca.DM(lmt) - tile(lts) * tendon) / tile(lopt * cos_alpha)
    v_along = ca.DM(vmt) - tile(lts) * ca.mtimes(diff, tendon)
    vm = v_along / tile(cos_alpha * vmax * lopt)
    fiber = act * muscle.active_force_length(lm) * muscle.force_velocity(vm) \
        + muscle.passive_force_length(lm)
    equilibrium = force - fiber * tile(cos_alpha)
    moments = ca.horzcat(*[ca.sum2(force * ca.DM(arms[:, :, j] * fmax[None, :]))
                           for j in range(n_coords)])
    moment_gap = moments + reserve - ca.DM(target)
    objective = ca.sumsqr(act) + ca.sumsqr(reserve / ca.DM(np.broadcast_to(r_opt, target.shape)))
    x = ca.vertcat(ca.vec(act), ca.vec(force), ca.vec(reserve))
    g = ca.vertcat(ca.vec(equilibrium), ca.vec(moment_gap))
    solver = ca.nlpsol("elastic_so", "ipopt", {"x": x, "f": objective, "g": g}, {
        "ipopt.linear_solver": "mumps", "ipopt.print_level": 5 if verbose else 0,
        "ipopt.sb": "yes", "print_time": False, "ipopt.max_iter": int(max_iterations),
        "ipopt.tol": float(tolerance), "ipopt.constr_viol_tol": 1e-9,
        "ipopt.mu_strategy": "adaptive"})
    vec = lambda v: np.asarray(v, float).reshape(-1, order="F")  # noqa: E731
    nm = n_frames * n_muscles
    lbx = np.concatenate([np.full(nm, minimum_activation), np.full(nm, force_bounds[0]),
                          np.full(n_frames * n_coords, -np.inf)])
    ubx = np.concatenate([np.ones(nm), np.full(nm, force_bounds[1]),
                          np.full(n_frames * n_coords, np.inf)])
    start = _time.perf_counter()
    sol = solver(x0=np.concatenate([vec(a0), vec(f0), vec(r0)]), lbx=lbx, ubx=ubx,
                 lbg=0.0, ubg=0.0)
    seconds = _time.perf_counter() - start
    stats = solver.stats()
    status, iterations = stats["return_status"], int(stats["iter_count"])
    if logger is not None:
        logger.info("elastic static optimization: IPOPT %s after %d iterations, %.1f s, "
                    "%d unknowns", status, iterations, seconds, x.numel())
    if status not in _IPOPT_SUCCESS:
        raise SolverError(f"elastic static optimization: IPOPT stopped with status "
                          f"'{status}' after {iterations} iterations")
    xs = np.asarray(sol["x"]).ravel()
    unpack = lambda v, cols: v.reshape(cols, n_frames).T  # noqa: E731
    activation = unpack(xs[:nm], n_muscles)
    f_norm = unpack(xs[nm:2 * nm], n_muscles)
    reserves = unpack(xs[2 * nm:], n_coords)
    # the fibre states, from the solution with the same formulas in NumPy
    tendon_norm = muscle.tendon_length_from_force(f_norm, tendon_strain, tendon_constants)
    tendon_velocity = lts * (frame_difference_matrix(n_frames, steps[0], periodic) @ tendon_norm)
    lm_v = (lmt - lts * tendon_norm) / (lopt * cos_alpha)
    vm_v = (vmt - tendon_velocity) / (cos_alpha * vmax * lopt)
    f_l = muscle.active_force_length(lm_v)
    f_v = muscle.force_velocity(vm_v)
    f_p = muscle.passive_force_length(lm_v)
    residual = fmax * np.abs(f_norm - (activation * f_l * f_v + f_p) * cos_alpha)
    tendon_force = f_norm * fmax
    fibres = muscle.ElasticTendonStates(
        time=t, names=names, activation=activation, fiber_length=lm_v * lopt,
        normalized_fiber_length=lm_v, fiber_velocity=vm_v * vmax * lopt,
        normalized_fiber_velocity=vm_v,
        pennation_angle=np.broadcast_to(np.arccos(cos_alpha), lmt.shape).copy(),
        tendon_length=lts * tendon_norm, tendon_velocity=tendon_velocity,
        tendon_force=tendon_force, active_fiber_force=fmax * activation * f_l * f_v,
        passive_fiber_force=fmax * f_p, active_force_length_multiplier=f_l,
        force_velocity_multiplier=f_v, max_residual=float(residual.max()),
        periodicity_gap=np.abs(lm_v[-1] - lm_v[0]) * lopt)
    return ElasticStaticOptimizationResult(
        t, names, coords, activation, reserves, muscle.muscle_moments(tendon_force, arms),
        target, tendon_force, normalized_fiber_length=lm_v,
        fiber_velocity=fibres.fiber_velocity, normalized_fiber_velocity=vm_v,
        tendon_force=tendon_force, solver_status=status, iterations=iterations,
        solve_seconds=seconds, max_equilibrium_residual=fibres.max_residual,
        fiber_states=fibres)
