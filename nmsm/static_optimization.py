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
1e4 its line search stalls on infeasible frames; ``scipy.optimize.lsq_linear`` solves the
same problem as bounded least squares but 3-5 times slower, see :func:`_solve_box_qp`.)

With **elastic tendons** (:func:`elastic_static_optimization`) the fibre length carries the
loading history, so the frames are coupled: one nonlinear program over the whole trial
(activations, normalized tendon forces as the state, reserves; the tendon-fibre force
balance of :func:`nmsm.muscle.elastic_tendon_states` at every frame, fibre velocity from
periodic second-order backward differences of the tendon stretch), solved by IPOPT with
exact derivatives from CasADi.

:func:`energy_static_optimization` keeps the rigid-tendon muscles and the moment constraint
but minimizes a metabolic energy model's own (smooth) rate instead of the sum of squared
activations: the least energy a model can assign to activations consistent with the
moments. The problem is not convex; it is solved frame by frame by IPOPT from several starts.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import muscle
from .console import console_to
from .errors import DataError, SolverError
# readers of the reference pipeline's files, public names of this module too
from .reference_files import read_muscle_analysis, read_osimx_parameters  # noqa: F401
from .results import read_metadata, read_table, write_metadata

#: Phase name in the metadata of a saved result (``result.json``, :mod:`nmsm.results`).
PHASE = "static_optimization"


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
    """min 0.5 xᵀ diag(h) x  s.t.  C x = d, lb <= x <= ub (h > 0), by dual semi-smooth Newton.

    Hand-written on purpose: eliminating the reserves turns the per-frame QP into the
    bounded least-squares problem of ``scipy.optimize.lsq_linear``
    (min ||[I; A / r_opt] a - [0; (M - b) / r_opt]||², 0 <= a <= 1), whose ``bvls`` method
    was measured against this one (2026-12): the same activations on the whole right leg
    (43 muscles, 101 frames: max difference 1.1e-12) and on the calibrated test cycle
    (2.2e-12), up to 2.2e-9 on the generic test cycle where large reserves act (BVLS is
    there nearer the optimum), but 3.4-5.1 times slower on the whole leg (0.32-0.50 s
    against 0.097 s); ``trf`` differs by up to 0.07 and is 40-70 times slower.
    """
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
        (muscle and inverse-dynamics moments), ``forces.sto`` and, last, ``result.json``
        (:mod:`nmsm.results`, phase ``static_optimization``: names and a summary) into
        ``folder``, each atomically."""
        folder = Path(folder)
        self._write_tables(folder)
        write_metadata(folder, PHASE, {
            "muscles": self.muscle_names, "coordinates": self.coordinate_names,
            "max_abs_reserve_moment": np.abs(self.reserve_moment).max(axis=0),
            "frames_with_reserve_above_1e-3": int((np.abs(self.reserve_moment) > 1e-3)
                                                  .any(axis=1).sum())})
        return folder

    def _write_tables(self, folder: Path):
        """The storage files of :meth:`save` (a variant adds its own before the metadata)."""
        import pandas as pd

        from . import io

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

    @classmethod
    def load(cls, folder) -> "StaticOptimizationResult":
        """Read a result written by :meth:`save` (also a folder of an earlier nmsm, with
        ``static_optimization.json``); DataError naming the folder or file when it is
        missing, holds another phase's result, or lacks a file or column."""
        meta = read_metadata(folder, PHASE, "static optimization result",
                             legacy="static_optimization.json")
        muscles, coords = meta["muscles"], meta["coordinates"]
        what = "static optimization result"
        reserves = [f"{c}_reserve" for c in coords]
        muscle_moments = [f"{c}_muscle_moment" for c in coords]
        id_moments = [f"{c}_inverse_dynamics_moment" for c in coords]
        acts = read_table(folder, "activations.sto", what, muscles + reserves)
        moments = read_table(folder, "moments.sto", what, muscle_moments + id_moments)
        forces = read_table(folder, "forces.sto", what, muscles)
        return cls(acts.index.to_numpy(), muscles, coords, acts[muscles].to_numpy(),
                   acts[reserves].to_numpy(), moments[muscle_moments].to_numpy(),
                   moments[id_moments].to_numpy(), forces[muscles].to_numpy())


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
    lbx = np.concatenate([np.full(n_muscles, activation_bounds[0]), np.full(n_coords, -np.inf)])
    ubx = np.concatenate([np.full(n_muscles, activation_bounds[1]), np.full(n_coords, np.inf)])
    x = np.zeros((n_frames, n_muscles + n_coords))
    # qpOASES prints its copyright notice to the C-level console even at printLevel none
    with console_to(os.devnull):
        solver = ca.conic("so_qp", "qpoases",
                          {"h": ca.DM(h).sparsity(),
                           "a": ca.DM(np.ones((n_coords, n_muscles + n_coords))).sparsity()},
                          {"printLevel": "none", "error_on_fail": True})
        for k in range(n_frames):
            rhs = target[k] - b[k]
            sol = solver(h=h, g=np.zeros(n_muscles + n_coords),
                         a=np.hstack([a_map[k], np.eye(n_coords)]), lba=rhs, uba=rhs,
                         lbx=lbx, ubx=ubx)
            x[k] = np.asarray(sol["x"]).ravel()
    return x[:, :n_muscles], x[:, n_muscles:]


# ------------------------------------------------------------------ elastic tendons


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
        return super().save(folder)

    def _write_tables(self, folder: Path):
        import pandas as pd

        from . import io

        super()._write_tables(folder)
        table = pd.DataFrame(index=pd.Index(self.time, name="time"))
        for j, name in enumerate(self.muscle_names):
            table[f"{name}_normalized_fiber_length"] = self.normalized_fiber_length[:, j]
            table[f"{name}_fiber_velocity"] = self.fiber_velocity[:, j]
        io.write_storage(folder / "fiber_states.sto", table, name="fiber_states")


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


def _trajectory_inputs(time, muscle_tendon_length, muscle_tendon_velocity, moment_arms,
                       inverse_dynamics_moments, params, coordinate_names):
    """Arrays and names of a static-optimization problem over a trial, checked: shapes,
    finite values (DataError naming frame and muscle or coordinate)."""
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
    return t, lmt, vmt, arms, target, names, coords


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
    import casadi as ca

    from . import ipopt

    t, lmt, vmt, arms, target, names, coords = _trajectory_inputs(
        time, muscle_tendon_length, muscle_tendon_velocity, moment_arms,
        inverse_dynamics_moments, params, coordinate_names)
    n_frames, n_muscles = lmt.shape
    n_coords = arms.shape[2]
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
    solver = ipopt.nlp_solver("elastic_so", {"x": x, "f": objective, "g": g},
                              max_iterations=max_iterations, tolerance=tolerance,
                              verbose=verbose, options={"ipopt.constr_viol_tol": 1e-9,
                                                        "ipopt.mu_strategy": "adaptive"})
    vec = lambda v: np.asarray(v, float).reshape(-1, order="F")  # noqa: E731
    nm = n_frames * n_muscles
    lbx = np.concatenate([np.full(nm, minimum_activation), np.full(nm, force_bounds[0]),
                          np.full(n_frames * n_coords, -np.inf)])
    ubx = np.concatenate([np.ones(nm), np.full(nm, force_bounds[1]),
                          np.full(n_frames * n_coords, np.inf)])
    sol = ipopt.solve(solver, x0=np.concatenate([vec(a0), vec(f0), vec(r0)]), lbx=lbx,
                      ubx=ubx, lbg=0.0, ubg=0.0)
    status, iterations, seconds = sol.status, sol.iterations, sol.seconds
    if logger is not None:
        logger.info("elastic static optimization: IPOPT %s after %d iterations, %.1f s, "
                    "%d unknowns", status, iterations, seconds, x.numel())
    ipopt.check(sol, "elastic static optimization")
    xs = sol.x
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


# ------------------------------------------------------------ energy-minimizing activations
def _checkpoint_interval(default):
    from .runtime import checkpoint_interval

    return checkpoint_interval(default)


def _energy_signature(model, *arrays_and_options) -> str:
    """A digest of everything an energy static optimization's frame solves depend on (a
    checkpoint of other inputs is not resumed)."""
    import hashlib
    import json

    h = hashlib.sha256(str(model).encode())

    def add(v):
        if isinstance(v, dict):
            for key in v:
                h.update(str(key).encode())
                add(v[key])
        elif isinstance(v, muscle.MuscleParameters) or hasattr(v, "__dataclass_fields__"):
            for key in v.__dataclass_fields__:
                h.update(key.encode())
                add(getattr(v, key))
        elif isinstance(v, (list, tuple)) and all(isinstance(x, str) for x in v):
            h.update(json.dumps(list(v)).encode())
        else:
            a = np.ascontiguousarray(np.asarray(v, float))
            h.update(str(a.shape).encode())
            h.update(a.tobytes())

    for v in arrays_and_options:
        add(v)
    return h.hexdigest()


#: Energy models :func:`energy_static_optimization` can minimize (keys of
#: :data:`nmsm.metabolics.MODELS`), with the smooth form each uses.
ENERGY_MODELS = ("U03", "U10", "B04")
#: Energy-rate scale of the objective, W per kg of muscle: E_ref = this x total muscle mass.
ENERGY_RATE_SCALE = 100.0


@dataclass
class EnergyStaticOptimizationResult(StaticOptimizationResult):
    """:class:`StaticOptimizationResult` of :func:`energy_static_optimization` plus:
    ``model`` (the energy model minimized), ``energy_rate`` (frames, muscles; W, the smooth
    model's rate on the returned activations), ``energy`` (J, its trapezoidal integral over
    the trial, all muscles), ``objective`` (the value minimized, dimensionless; see the
    function), ``energy_scale`` (W, E_ref), the solver's record (``solver_status``:
    ``Solve_Succeeded`` when every frame's kept solution has that IPOPT status, else
    ``Solved_To_Acceptable_Level``; ``iterations`` and ``solve_seconds`` of all frames and
    starts together; ``build_seconds``) and ``starts``: one dict per start (``start``,
    ``frames_solved``, ``frames_chosen`` (frames where its solution was kept),
    ``iterations``, ``seconds``, ``objective``, ``energy`` in J of its own solution)."""

    model: str
    energy_rate: np.ndarray
    energy: float
    objective: float
    energy_scale: float
    solver_status: str
    iterations: int
    solve_seconds: float
    build_seconds: float
    starts: list


def rigid_tendon_energy_rate(model, activation, normalized_fiber_length, fiber_velocity,
                             max_active_fiber_force, passive_fiber_force,
                             active_force_length_multiplier, metabolic_parameters):
    """Smooth per-muscle energy rate (W) of ``model`` (U03, U10 or B04) of a rigid-tendon
    muscle whose fibre states do not depend on activation, with excitation = activation:
    active fibre force = a x ``max_active_fiber_force`` (N, F_max f_L f_V). Vectors of one
    length (muscle-frames) with ``metabolic_parameters`` of the same length; NumPy or
    CasADi ``activation``. U03 is :func:`nmsm.metabolics.umberger2010_smooth` with
    ``include_negative_mechanical_work=True``, U10 the same without, B04
    :func:`nmsm.metabolics.bhargava2004_smooth`."""
    from . import metabolics

    a = activation
    if model == "B04":
        return metabolics.bhargava2004_smooth(
            a, a, normalized_fiber_length, fiber_velocity, a * max_active_fiber_force,
            passive_fiber_force, active_force_length_multiplier, metabolic_parameters)
    if model in ("U03", "U10"):
        return metabolics.umberger2010_smooth(
            a, a, normalized_fiber_length, fiber_velocity, a * max_active_fiber_force,
            active_force_length_multiplier, metabolic_parameters,
            include_negative_mechanical_work=(model == "U03"))
    raise DataError(f"unknown energy model '{model}' (use one of {', '.join(ENERGY_MODELS)})")


def energy_static_optimization(time, muscle_tendon_length, muscle_tendon_velocity, moment_arms,
                               inverse_dynamics_moments, params: muscle.MuscleParameters,
                               metabolic_parameters, model="U10", coordinate_names=None,
                               reserve_optimal_moment=0.01, regularization=1e-4, initial=None,
                               max_iterations=1000, tolerance=1e-8,
                               logger=None, verbose=False,
                               checkpoint=None) -> EnergyStaticOptimizationResult:
    """Rigid-tendon static optimization that minimizes a metabolic energy model.

    Same muscle model, geometry and moment constraint as :func:`static_optimization`
    (moment = A a + b + r = M^ID at every frame, 0 <= a <= 1), but the objective is the
    chosen energy model's own smooth rate (:func:`rigid_tendon_energy_rate`: excitation =
    activation, fibre length and velocity of the rigid tendon, independent of a; active
    fibre force linear in a), summed over muscles and frames:

    .. math:: \\min_{a, r} \\sum_k \\Big[\\frac{1}{E_{ref}} \\sum_i \\dot E_i(a_{ki})
       + \\sum_j \\Big(\\frac{r_{kj}}{r^{opt}_j}\\Big)^2 + w \\sum_i a_{ki}^2\\Big]

    with E_ref = :data:`ENERGY_RATE_SCALE` (100 W/kg) x total muscle mass (W; it makes the
    energy term O(1) per frame like the sum of squares of :func:`static_optimization`, so
    the reserve penalty keeps the same meaning) and ``regularization`` w (small; it only
    breaks ties). ``metabolic_parameters`` (:class:`nmsm.metabolics.MetabolicParameters`,
    the muscles of ``params`` in the same order) gives masses and fibre types; ``model``
    is ``"U03"``, ``"U10"`` or ``"B04"``.

    The problem is **not convex** (Umberger's A^0.6 and Bhargava's sin(pi a / 2) are
    concave), so IPOPT (MUMPS, exact Hessian from CasADi, monotone barrier from mu = 0.01,
    linear constraints) finds a local minimum. With rigid tendons the frames do not
    interact, so the sum over frames is minimized frame by frame: one small NLP built once
    with the frame's data as parameters and solved at every frame. (One NLP over all frames
    has the same minimizers but was measured to stall: on the whole leg it had not
    converged after 1000 iterations, because IPOPT's step length is shared by all frames and
    the strongly concave A^0.6 near a = 0 makes some frame limit it at every iteration.)
    Each frame is started from several points and the best converged local minimum is
    kept (per frame, which is the best over all combinations of starts): by default the
    sum-of-squares QP solution (:func:`static_optimization`), half of it, and the
    solution of the mass-weighted QP (min sum m_i a_i^2); ``initial`` replaces them by one
    array (frames, muscles) or a dict {label: array}. Raises :class:`SolverError` when
    IPOPT fails from every start at some frame, :class:`DataError` on bad input.
    ``logger`` gets one line per start; ``result.starts`` holds the record of each.
    ``checkpoint`` (a :class:`nmsm.runtime.Checkpoint`) stores the frame solutions every
    :func:`nmsm.runtime.checkpoint_interval` (default 20) frames; a run on the same inputs
    resumes after the last stored frame (the frames are independent, so the result is the
    uninterrupted run's).
    """
    import time as _time

    import casadi as ca

    from . import ipopt, metabolics

    if model not in ENERGY_MODELS:
        raise DataError(f"unknown energy model '{model}' (use one of {', '.join(ENERGY_MODELS)})")
    t, lmt, vmt, arms, target, names, coords = _trajectory_inputs(
        time, muscle_tendon_length, muscle_tendon_velocity, moment_arms,
        inverse_dynamics_moments, params, coordinate_names)
    n_frames, n_muscles = lmt.shape
    n_coords = arms.shape[2]
    if n_frames > 1 and np.any(np.diff(t) <= 0):
        raise DataError("time must increase")
    mp = metabolic_parameters
    if list(mp.names) != names:
        first = next((f"'{x}' vs '{y}'" for x, y in zip(mp.names, names) if x != y),
                     f"{len(mp.names)} vs {len(names)} muscles")
        raise DataError("metabolic parameters and muscle parameters name different muscles "
                        f"(first difference: {first})")
    r_opt = np.broadcast_to(np.asarray(reserve_optimal_moment, float), (n_coords,))
    if np.any(r_opt <= 0):
        raise DataError("reserve_optimal_moment must be > 0")
    if regularization < 0:
        raise DataError(f"regularization must be >= 0, got {regularization}")

    # --- fixed fibre states of the rigid tendon (metabolics.rigid_tendon_state at a = 1)
    ones = np.ones_like(lmt)
    state = metabolics.rigid_tendon_state(ones, ones, lmt, vmt, params)
    fixed = np.stack([state.normalized_fiber_length, state.fiber_velocity,
                      state.active_fiber_force, state.passive_fiber_force,
                      state.active_force_length_multiplier], axis=1)  # (frames, 5, muscles)
    energy_scale = ENERGY_RATE_SCALE * float(np.sum(mp.mass))

    def rates_of(activation):  # (frames, muscles) -> W, NumPy
        return np.stack([rigid_tendon_energy_rate(model, activation[k], *fixed[k], mp)
                         for k in range(n_frames)])

    # --- starting points
    rigid = static_optimization(t, lmt, vmt, arms, target, params, coords, r_opt)
    a_map, b = moment_model(lmt, vmt, arms, params)
    if initial is None:
        weighted = np.zeros_like(lmt)
        h = np.concatenate([2.0 * mp.mass / np.mean(mp.mass), 2.0 / r_opt ** 2])
        lb = np.concatenate([np.zeros(n_muscles), np.full(n_coords, -np.inf)])
        ub = np.concatenate([np.ones(n_muscles), np.full(n_coords, np.inf)])
        for k in range(n_frames):
            x = _solve_box_qp(h, np.hstack([a_map[k], np.eye(n_coords)]), target[k] - b[k], lb, ub)
            weighted[k] = x[:n_muscles]
        starts = {"sum-of-squares QP": rigid.activation, "0.5 x QP": 0.5 * rigid.activation,
                  "mass-weighted QP": weighted}
    elif isinstance(initial, dict):
        starts = dict(initial)
    else:
        starts = {"given": initial}
    for label, value in starts.items():
        value = np.asarray(value, float)
        if value.shape != lmt.shape or not np.isfinite(value).all():
            raise DataError(f"initial activations '{label}' must be finite, shape {lmt.shape} "
                            f"(got {value.shape})")
        starts[label] = np.clip(value, 0.0, 1.0)

    # --- one NLP per frame (the frames are independent with rigid tendons), built once with
    # the frame's data as parameters: x = [a, r], constraint A a + r = M^ID - b
    build = _time.perf_counter()
    act = ca.SX.sym("activation", n_muscles)
    reserve = ca.SX.sym("reserve", n_coords)
    a_par = ca.SX.sym("moment_matrix", n_coords, n_muscles)
    state_par = ca.SX.sym("fiber_states", n_muscles, 5)
    rate = rigid_tendon_energy_rate(model, act, *[state_par[:, c] for c in range(5)], mp)
    objective = (ca.sum1(rate) / energy_scale + ca.sumsqr(reserve / r_opt)
                 + regularization * ca.sumsqr(act))
    solver = ipopt.nlp_solver("energy_so", {
        "x": ca.vertcat(act, reserve), "p": ca.vertcat(ca.vec(a_par), ca.vec(state_par)),
        "f": objective, "g": ca.mtimes(a_par, act) + reserve},
        max_iterations=max_iterations, tolerance=tolerance, verbose=verbose,
        options={"ipopt.constr_viol_tol": 1e-10, "ipopt.jac_c_constant": "yes",
                 "ipopt.mu_strategy": "monotone", "ipopt.mu_init": 1e-2})
    build_seconds = _time.perf_counter() - build
    lbx = np.concatenate([np.zeros(n_muscles), np.full(n_coords, -np.inf)])
    ubx = np.concatenate([np.ones(n_muscles), np.full(n_coords, np.inf)])
    vec = lambda v: np.asarray(v, float).reshape(-1, order="F")  # noqa: E731
    labels = list(starts)
    n_starts = len(labels)
    objective_of = np.full((n_starts, n_frames), np.inf)
    solutions = np.zeros((n_starts, n_frames, n_muscles + n_coords))
    statuses = np.empty((n_starts, n_frames), dtype=object)
    iterations = np.zeros((n_starts, n_frames), dtype=int)
    seconds = np.zeros(n_starts)
    done = 0  # frame solves finished, start by start
    signature = _energy_signature(model, t, lmt, vmt, arms, target, params, mp, r_opt,
                                  regularization, max_iterations, tolerance, starts)
    if checkpoint is not None:
        saved = checkpoint.load()
        if saved is not None and saved[1].get("signature") == signature:
            arrays, meta = saved
            done = int(meta["done"])
            objective_of, solutions = arrays["objective"], arrays["solutions"]
            iterations, seconds = arrays["iterations"], arrays["seconds"]
            statuses = arrays["statuses"].astype(object)
            if logger is not None:
                logger.info("energy static optimization (%s): resuming from the checkpoint "
                            "after %d of %d frame solves", model, done, n_starts * n_frames)
        elif saved is not None and logger is not None:
            logger.info("energy static optimization: the checkpoint in %s is of other "
                        "inputs; starting over", checkpoint.folder)
    every = _checkpoint_interval(20)

    def save_checkpoint(count):
        checkpoint.save({"objective": objective_of, "solutions": solutions,
                         "iterations": iterations, "seconds": seconds,
                         "statuses": np.array([str(x) for x in statuses.ravel()]).reshape(
                             statuses.shape)}, {"signature": signature, "done": count})

    for s_idx, label in enumerate(labels):
        if done >= (s_idx + 1) * n_frames:
            continue
        a0 = starts[label]
        r0 = target - b - np.einsum("fcm,fm->fc", a_map, a0)
        start = _time.perf_counter()
        for k in range(done - s_idx * n_frames if done > s_idx * n_frames else 0, n_frames):
            sol = ipopt.solve(solver, x0=np.concatenate([a0[k], r0[k]]), p=np.concatenate(
                [vec(a_map[k]), vec(fixed[k].T)]), lbx=lbx, ubx=ubx, lbg=target[k] - b[k],
                ubg=target[k] - b[k])
            statuses[s_idx, k] = sol.status
            iterations[s_idx, k] = sol.iterations
            solutions[s_idx, k] = sol.x
            if sol.converged:
                objective_of[s_idx, k] = sol.objective
            if checkpoint is not None and (k + 1) % every == 0 and k + 1 < n_frames:
                save_checkpoint(s_idx * n_frames + k + 1)
        seconds[s_idx] += _time.perf_counter() - start
        if checkpoint is not None:
            save_checkpoint((s_idx + 1) * n_frames)
    failed = ~np.isfinite(objective_of).any(axis=0)
    if failed.any():
        k = int(np.argmax(failed))
        raise SolverError(f"energy static optimization ({model}): IPOPT failed at frame {k} "
                          "from every start: " + "; ".join(
                              f"{lab}: {statuses[i, k]}" for i, lab in enumerate(labels)))
    chosen = np.argmin(objective_of, axis=0)  # best start per frame (frames are independent)
    x_best = solutions[chosen, np.arange(n_frames)]
    activation = np.clip(x_best[:, :n_muscles], 0.0, 1.0)
    reserves = x_best[:, n_muscles:]
    rates = rates_of(activation)

    def cycle_energy(r):
        return metabolics.metabolic_cost(t, r.sum(axis=1)) if n_frames > 1 else float(r.sum())

    records = []
    for s_idx, label in enumerate(labels):
        ok = np.isfinite(objective_of[s_idx])
        a_s = np.clip(solutions[s_idx, :, :n_muscles], 0.0, 1.0)
        records.append({
            "start": label, "frames_solved": int(ok.sum()),
            "frames_chosen": int((chosen == s_idx).sum()),
            "iterations": int(iterations[s_idx].sum()), "seconds": float(seconds[s_idx]),
            "objective": float(objective_of[s_idx].sum()) if ok.all() else float("inf"),
            "energy": cycle_energy(rates_of(a_s)) if ok.all() else float("nan")})
        if logger is not None:
            logger.info("energy static optimization (%s), start '%s': IPOPT solved %d/%d "
                        "frames, %d iterations, %.1f s, objective %.6g, energy %.4g J", model,
                        label, ok.sum(), n_frames, iterations[s_idx].sum(), seconds[s_idx],
                        records[-1]["objective"], records[-1]["energy"])
    best_status = statuses[chosen, np.arange(n_frames)]
    status = ("Solve_Succeeded" if all(x == "Solve_Succeeded" for x in best_status)
              else "Solved_To_Acceptable_Level")
    forces = muscle.muscle_tendon_force(activation, lmt, vmt, params)
    return EnergyStaticOptimizationResult(
        t, names, coords, activation, reserves, muscle.muscle_moments(forces, arms), target,
        forces, model=model, energy_rate=rates, energy=cycle_energy(rates),
        objective=float(objective_of[chosen, np.arange(n_frames)].sum()),
        energy_scale=energy_scale, solver_status=status,
        iterations=int(iterations.sum()), solve_seconds=float(seconds.sum()),
        build_seconds=build_seconds, starts=records)
