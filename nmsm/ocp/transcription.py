"""Direct collocation of a :class:`~nmsm.ocp.problem.Problem` (the module docstring of
:mod:`nmsm.ocp` states the problem) in three steps:

- :func:`build`: the scaled NLP variables (:func:`variables`), constraints
  (:func:`constraints`), cost (:func:`cost`), bounds and start (:func:`bounds`), and the
  exact constraint Jacobian and Lagrangian Hessian assembled node by node
  (:func:`derivative_functions`);
- :func:`solve`: IPOPT through :mod:`nmsm.ipopt` (MUMPS, exact derivatives), with a
  progress bar and periodic checkpoints (:class:`nmsm.ipopt.Monitor`), resuming from a
  checkpoint; a solution only when IPOPT reports success, else SolverError;
- :func:`unpack`: the solution in physical units.

:func:`solve_collocation` runs the three. Units: SI, radians.
"""
from __future__ import annotations

import time as _time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .. import dynamics
from ..errors import SolverError
from ..ipopt import Monitor, nlp_solver
from ..ipopt import solve as run_ipopt
from ..runtime import Checkpoint, checkpoint_interval, phase_logger, progress
from . import costs
from .data import loads_from_reactions
from .problem import Problem
from .torque_model import TorqueDrivenModel


def time_based_target(values, final_time):
    """Targets sampled at t_k = k T0 / N (``values``: (N+1, k)), re-evaluated at the node
    times t_k = k h of a CasADi step h: the natural cubic spline through the samples
    (OpenSim's, linearly extrapolated; :func:`nmsm.dynamics.function_expression`), exact at
    h = T0/N. Returns f(h) -> (k, N+1)."""
    values = np.asarray(values, dtype=float)
    n = values.shape[0] - 1
    t = np.linspace(0.0, final_time, n + 1)

    x = ca.SX.sym("t")
    spline = ca.Function("spline", [x], [dynamics.spline_columns(t, values, x)])

    def evaluate(h):
        return ca.horzcat(*[spline(k * h) for k in range(n + 1)])

    return evaluate


@dataclass
class Variables:
    """The scaled NLP variables ``z`` (physical = scale * scaled): per block (key, rows,
    columns, scale (rows,)) the physical matrix ``V[key]`` (rows x columns; q u a tau G c
    per node, jerk per interval), the final time ``T`` (s) and the step ``h = T / N``."""
    blocks: list
    sizes: list
    z: ca.MX
    V: dict
    T: object
    h: object
    final_time_scale: float
    free_time: bool


@dataclass
class Constraints:
    """Scaled constraints ``g(z, TAU)`` with bounds and row kinds (for reporting); TAU
    stands for the inverse-dynamics forces (and modeled foot reactions) at the nodes."""
    g: list
    lbg: list
    ubg: list
    kinds: list
    TAU: ca.MX
    points: ca.DM
    loads: object
    activation: object = None
    strength_args: tuple = ()


@dataclass
class Transcription:
    """The NLP of one problem: ``nlp`` (x, f, g), start and bounds, the derivative
    options for IPOPT (jac_g, hess_lag) and what :func:`unpack` needs."""
    variables: Variables
    nlp: dict
    x0: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    kinds: list
    derivatives: dict
    metabolic_value: object
    derivative_seconds: float

    @property
    def n_variables(self) -> int:
        return int(self.variables.z.shape[0])

    @property
    def n_constraints(self) -> int:
        return int(self.nlp["g"].shape[0])


def _scale_of(x, floor):
    return np.maximum(np.abs(np.asarray(x)).max(axis=0), floor)


def variables(model: TorqueDrivenModel, spec: Problem) -> Variables:
    """The NLP variables of ``spec``, scaled by the largest magnitude of the start."""
    N, nf, na = spec.n_intervals, len(model.free), len(model.actuated)
    nb = len(model.load_bodies)
    free_time = spec.final_time_bounds is not None
    g0 = spec.guess
    s_q = _scale_of(g0["q"], 0.1)
    s_u = _scale_of(g0["u"], 1.0)
    s_a = _scale_of(g0["a"], 10.0)
    s_j = _scale_of(g0["jerk"], 100.0)
    s_tau = _scale_of(g0["tau"], 10.0) if na else np.zeros(0)
    s_G = np.tile(np.r_[[500.0] * 3, [50.0] * 3], nb)
    s_T = spec.final_time

    blocks = [("q", nf, N + 1, s_q), ("u", nf, N + 1, s_u), ("a", nf, N + 1, s_a),
              ("tau", na, N + 1, s_tau), ("G", 6 * nb, N + 1, s_G), ("jerk", nf, N, s_j)]
    muscles = spec.muscles
    if muscles is not None:
        s_c = _scale_of(g0["c"], 0.1)
        blocks.append(("c", muscles.n_synergies, N + 1, s_c))
        if spec.strength_variables:
            blocks.append(("strength", len(spec.strength_variables), 1,
                           np.ones(len(spec.strength_variables))))
        if spec.assistive_torques:
            blocks.append(("assist", len(spec.assistive_torques), int(spec.assistive_nodes),
                           np.array(list(spec.assistive_torques.values()), dtype=float)))
    sizes = [r * c for _, r, c, _ in blocks] + [1 if free_time else 0]
    z = ca.MX.sym("z", int(sum(sizes)))
    V, offset = {}, 0
    for (key, rows, cols, sc), size in zip(blocks, sizes):
        V[key] = ca.diag(ca.DM(sc)) @ ca.reshape(z[offset:offset + size], rows, cols) \
            if rows else ca.MX(0, cols)
        offset += size
    T = z[offset] * s_T if free_time else ca.DM(spec.final_time)
    return Variables(blocks, sizes, z, V, T, T / N, s_T, free_time)


def _scale(v: Variables, key):
    return next(b[3] for b in v.blocks if b[0] == key)


def _targets(spec: Problem, h):
    """Targets at the nodes: by phase, or by time (periodic) in the verification."""
    def target(values):
        if spec.target_period is None:
            return ca.DM(np.asarray(values).T)
        step = ca.SX.sym("h")
        f = ca.Function("target", [step], [time_based_target(values, spec.target_period)(step)])
        return f(h)
    return target


def constraints(model: TorqueDrivenModel, spec: Problem, v: Variables) -> Constraints:
    """Integration, pelvis residuals, actuation, periodicity, modeled contact, mean speed
    and (synergy-driven) kinetic consistency and activation bounds, scaled."""
    N, nf, na = spec.n_intervals, len(model.free), len(model.actuated)
    nb = len(model.load_bodies)
    q, u, a, tau, G, jerk = (v.V[k] for k in ("q", "u", "a", "tau", "G", "jerk"))
    c_syn = v.V.get("c")
    h, T = v.h, v.T
    s_q, s_u, s_a, s_G = (_scale(v, k) for k in ("q", "u", "a", "G"))
    s_tau = _scale(v, "tau")
    g, lbg, ubg, kinds = [], [], [], []

    def add(expr, kind, lo=0.0, hi=0.0):
        expr = ca.vec(expr)
        g.append(expr)
        lbg.append(np.full(expr.shape[0], lo))
        ubg.append(np.full(expr.shape[0], hi))
        kinds.append((kind, expr.shape[0]))

    q0, q1 = q[:, :-1], q[:, 1:]
    u0, u1 = u[:, :-1], u[:, 1:]
    a0, a1 = a[:, :-1], a[:, 1:]
    add(ca.diag(ca.DM(1 / s_q)) @ (q1 - (q0 + h * u0 + h ** 2 / 2 * a0 + h ** 3 / 6 * jerk)),
        "integration")
    add(ca.diag(ca.DM(1 / s_u)) @ (u1 - (u0 + h * a0 + h ** 2 / 2 * jerk)), "integration")
    add(ca.diag(ca.DM(1 / s_a)) @ (a1 - (a0 + h * jerk)), "integration")
    points = ca.DM(spec.load_points.T) if nb else ca.DM(0, N + 1)
    loads = []
    for k in range(nb):
        loads += [G[6 * k:6 * k + 3, :], points[3 * k:3 * k + 3, :], G[6 * k + 3:6 * k + 6, :]]
    L = ca.vertcat(*loads) if loads else ca.DM(0, N + 1)
    # the constraints are affine in the inverse-dynamics forces: build them on a free
    # symbol TAU standing for those forces, so their exact derivatives can be assembled
    # node by node (derivative_functions)
    foot_contact = spec.foot_contact
    n_out = nf + (6 * nb if foot_contact is not None else 0)
    TAU = ca.MX.sym("tau_id", n_out, N + 1)
    ri = model.residual_index
    add(TAU[ri, :], "residual")
    if na:
        add(ca.diag(ca.DM(1 / s_tau)) @ (TAU[model.actuated_index, :] - tau), "actuation")
    exclude = [model.index[c] for c in spec.periodic_exclude]
    keep = [i for i in range(nf) if i not in exclude]
    add(ca.diag(ca.DM(1 / s_q[keep])) @ (q[keep, -1] - q[keep, 0]), "periodicity")
    add(ca.diag(ca.DM(1 / s_u)) @ (u[:, -1] - u[:, 0]), "periodicity")
    if foot_contact is not None:
        # the ground reactions are the spring grids' (TAU's last rows); their periodicity
        # follows from that of q and u, so it is not imposed twice
        add(ca.diag(ca.DM(1 / s_G)) @ (TAU[nf:, :] - G), "contact")
    elif nb:
        add(ca.diag(ca.DM(1 / s_G)) @ (G[:, -1] - G[:, 0]), "periodicity")
    for cname, speed in spec.speed_goal.items():
        i = model.index[cname]
        add((q[i, -1] - q[i, 0] - speed * T) / s_q[i], "speed")
    out = Constraints(g, lbg, ubg, kinds, TAU, points, L)
    muscles = spec.muscles
    if muscles is not None:
        # kinetic consistency: muscle moments = the joint torques (= inverse dynamics)
        rows = [model.actuated.index(cname) for cname in muscles.coordinates]
        stimulated = spec.added_excitation is not None
        muscle_function = muscles.casadi_function(model, spec.strength_variables, stimulated)
        strength_args = (ca.repmat(v.V["strength"], 1, N + 1),) if spec.strength_variables else ()
        # electrical stimulation adds to the synergy excitation
        excitation = (ca.DM(np.asarray(spec.added_excitation, dtype=float).T),) \
            if stimulated else ()
        moments, activation = muscle_function.map(N + 1, "thread", 2)(q, u, c_syn,
                                                                     *strength_args,
                                                                     *excitation)
        if spec.prescribed_torques or spec.orthoses:
            moments = moments + _fixed_moments(model, spec, q, muscles.coordinates)
        if spec.assistive_torques:
            # assistive torques (e.g. an exoskeleton) add to the muscle moments
            at_nodes = v.V["assist"] @ ca.DM(periodic_interpolation(spec.phase,
                                                                  spec.assistive_nodes).T)
            names = list(spec.assistive_torques)
            moments = ca.vertcat(*[moments[k, :] + at_nodes[names.index(cname), :]
                                   if cname in names else moments[k, :]
                                   for k, cname in enumerate(muscles.coordinates)])
        add(ca.diag(ca.DM(1 / s_tau[rows])) @ (moments - tau[rows, :]), "kinetic")
        add(activation, "activation", 0.0, 1.0)
        out.activation, out.strength_args = activation, strength_args
    return out


def _fixed_moments(model, spec: Problem, q, coordinates):
    """The fixed interventions' moments on the muscle ``coordinates`` at the nodes (N m):
    prescribed torques (a profile over the cycle) plus orthoses' ``-k (q - q0)``."""
    rows = []
    for cname in coordinates:
        row = ca.DM(np.asarray(spec.prescribed_torques.get(
            cname, np.zeros(spec.n_intervals + 1)), dtype=float)).T
        if cname in spec.orthoses:
            stiffness, neutral = spec.orthoses[cname]
            row = row - stiffness * (q[model.index[cname], :] - neutral)
        rows.append(row)
    return ca.vertcat(*rows)


def cost(model: TorqueDrivenModel, spec: Problem, v: Variables, cons: Constraints):
    """The cost: mean squared errors of the tracked targets over their allowable errors,
    the optional terms (synergy and muscle activations, effort, metabolic cost, the user's
    term) and the jerk regularization. Returns (cost, metabolic value or None)."""
    N, nf, na = spec.n_intervals, len(model.free), len(model.actuated)
    nb = len(model.load_bodies)
    q, u, a, tau, G, jerk = (v.V[k] for k in ("q", "u", "a", "tau", "G", "jerk"))
    c_syn = v.V.get("c")
    muscles, activation = spec.muscles, cons.activation
    target = _targets(spec, v.h)
    total = 0
    n_nodes = N + 1
    nodes = slice(0, n_nodes)
    if spec.coordinate_target is not None:
        e = ca.diag(ca.DM(1 / spec.coordinate_error)) @ (q - target(spec.coordinate_target))
        total += ca.sumsqr(e[:, nodes]) / (nf * n_nodes)
    tracked = list(range(na)) if spec.torque_tracked is None else list(spec.torque_tracked)
    if spec.torque_target is not None and tracked:
        e = (tau[tracked, :] - target(np.asarray(spec.torque_target)[:, tracked])) \
            / spec.torque_error
        total += ca.sumsqr(e[:, nodes]) / (len(tracked) * n_nodes)
    if muscles is not None and spec.synergy_target is not None:
        e = (c_syn - target(spec.synergy_target)) / spec.synergy_error
        total += ca.sumsqr(e[:, nodes]) / (muscles.n_synergies * n_nodes)
    if muscles is not None and spec.activation_effort_error is not None:
        total += ca.sumsqr(activation / spec.activation_effort_error) / (
            len(muscles.muscle_names) * n_nodes)
    if muscles is not None and spec.activation_target is not None:
        tracked_muscles = list(spec.activation_tracked)
        e = (activation[tracked_muscles, :] - target(spec.activation_target)) \
            / spec.activation_error
        total += ca.sumsqr(e[:, nodes]) / (len(tracked_muscles) * n_nodes)
    metabolic = None
    if muscles is not None and spec.metabolic is not None:
        rate = costs.metabolic_rate_function(muscles, model, spec).map(N + 1, "thread", 2)(
            q, u, c_syn, *cons.strength_args)
        metabolic = costs.metabolic_value(rate, v.h, v.T, q, model, spec.metabolic)
        total += (metabolic / spec.metabolic["error"]) ** 2
    if spec.grf_target is not None and nb:
        e = ca.diag(ca.DM(1 / spec.grf_error)) @ (G - target(spec.grf_target))
        total += ca.sumsqr(e[:, nodes]) / (6 * nb * n_nodes)
    total += ca.sumsqr(ca.diag(ca.DM(1 / spec.jerk_error)) @ jerk) / (nf * N)
    if spec.extra_cost is not None:
        c_nodes = c_syn if c_syn is not None else ca.MX(0, N + 1)
        values = spec.extra_cost.map(N + 1, "serial")(q, u, a, tau, G, c_nodes)
        total += spec.extra_cost_weight * ca.sum2(values) / n_nodes
    return total, metabolic


def bounds(model: TorqueDrivenModel, spec: Problem, v: Variables):
    """(x0, lbx, ubx) of the scaled variables: contact phases, non-negative synergy
    activations, strength and assistive-torque bounds, torque limits, coordinate bounds,
    fixed starts and the final time's bounds; the start clipped into them."""
    nb = len(model.load_bodies)
    foot_contact = spec.foot_contact
    lbx, ubx, x0 = [], [], []
    for (key, rows, cols, sc), size in zip(v.blocks, v.sizes):
        if not rows:
            continue
        guess = np.asarray(spec.guess[key], dtype=float).T / sc[:, None]
        lo = np.full((rows, cols), -np.inf)
        hi = np.full((rows, cols), np.inf)
        if key == "G" and foot_contact is None:
            for k in range(nb):
                off = ~spec.contact[:, k]
                lo[6 * k:6 * k + 6, off] = 0.0
                hi[6 * k:6 * k + 6, off] = 0.0
                lo[6 * k + 1, ~off] = 0.0           # the ground pushes, never pulls
            guess = np.clip(guess, lo, hi)
        if key == "c":
            lo[:, :] = 0.0                          # synergy activations are non-negative
            guess = np.clip(guess, lo, hi)
        if key == "strength":
            lo[:, 0], hi[:, 0] = spec.strength_bounds[:, 0], spec.strength_bounds[:, 1]
            guess = np.clip(guess, lo, hi)
        if key == "assist":
            lo[:, :], hi[:, :] = -1.0, 1.0          # |assistive torque| <= its bound
            guess = np.clip(guess, lo, hi)
        if key == "tau":
            for cname, (lower, upper) in spec.torque_limits.items():
                i = model.actuated.index(cname)
                lo[i, :], hi[i, :] = lower / sc[i], upper / sc[i]
            guess = np.clip(guess, lo, hi)
        if key == "q" and spec.coordinate_bounds is not None:
            lo[:, :] = (spec.coordinate_bounds[0] / sc)[:, None]
            hi[:, :] = (spec.coordinate_bounds[1] / sc)[:, None]
            guess = np.clip(guess, lo, hi)
        if key == "q":
            for cname, value in spec.fixed_start.items():
                i = model.index[cname]
                lo[i, 0] = hi[i, 0] = guess[i, 0] = value / sc[i]
        lbx.append(lo.T.ravel(order="C").reshape(-1))
        ubx.append(hi.T.ravel().reshape(-1))
        x0.append(guess.T.ravel())
    # CasADi reshape is column-major: column k (node k) is contiguous
    if v.free_time:
        lo_t, hi_t = spec.final_time_bounds
        lbx.append([lo_t / v.final_time_scale])
        ubx.append([hi_t / v.final_time_scale])
        x0.append([1.0])
    lbx, ubx, x0 = (np.concatenate(b) for b in (lbx, ubx, x0))
    return x0, lbx, ubx


def build(model: TorqueDrivenModel, spec: Problem) -> Transcription:
    """The collocation NLP of ``spec`` with its exact derivatives."""
    N = spec.n_intervals
    v = variables(model, spec)
    cons = constraints(model, spec, v)
    f, metabolic = cost(model, spec, v, cons)
    x0, lbx, ubx = bounds(model, spec, v)
    gg = ca.vertcat(*cons.g)
    lbg, ubg = np.concatenate(cons.lbg), np.concatenate(cons.ubg)
    q, u, a = v.V["q"], v.V["u"], v.V["a"]
    t0 = _time.perf_counter()
    foot_contact = spec.foot_contact
    if foot_contact is not None:
        tau_id = foot_contact._node.map(N + 1, "thread", 2)(q, u, a, cons.points)
        node = (*foot_contact.node_derivatives(), ("q", "u", "a"), cons.TAU.shape[0])
    else:
        id_function = model.moving_point_dynamics() if spec.moving_points else \
            model.inverse_dynamics
        tau_id = id_function.map(N + 1, "thread", 2)(q, u, a, cons.loads)
        node = None
    derivatives = derivative_functions(model, v.z, cons.TAU, tau_id, f, gg, v.blocks, v.sizes,
                                       cons.points, N, spec.moving_points, node)
    g_real = ca.Function("g_affine_in_tau", [v.z, cons.TAU], [gg])(v.z, tau_id)
    return Transcription(v, {"x": v.z, "f": f, "g": g_real}, x0, lbx, ubx, lbg, ubg,
                         cons.kinds, derivatives, metabolic, _time.perf_counter() - t0)


def solve(tr: Transcription, spec: Problem, name, results_dir=None, checkpoint_every=10,
          resume=True, show_progress=True):
    """Solve ``tr`` with IPOPT; returns (scaled solution x, report). Resumes from (and
    periodically writes) ``<results_dir>/<name>_checkpoint``; SolverError (the last
    iterate checkpointed) unless IPOPT reports success."""
    logger = phase_logger("ocp", results_dir)
    nx, ng, N = tr.n_variables, tr.n_constraints, spec.n_intervals
    x0, lbx, ubx, lbg, ubg = tr.x0, tr.lbx, tr.ubx, tr.lbg, tr.ubg
    checkpoint = Checkpoint(results_dir, f"{name}_checkpoint", logger) if results_dir else None
    meta = dict(problem=name, n_variables=int(nx), n_constraints=int(ng))
    if checkpoint is not None and resume:
        saved = checkpoint.load()
        if saved is not None and saved[1].get("n_variables") == nx and \
                saved[1].get("problem") == name:
            x0 = np.clip(saved[0]["x"], lbx, ubx)
            logger.info("%s: resuming from the checkpoint of iteration %s", name,
                        saved[1].get("iteration"))
    max_iter = int(spec.ipopt.get("max_iter", 500))
    bar = progress(total=max_iter, desc=f"{name} (IPOPT)") if show_progress else None
    every = checkpoint_interval(checkpoint_every)

    def on_iteration(iteration, x, objective):
        if bar is not None:
            bar.update(1)
            bar.set_postfix(cost=objective)
        if checkpoint is not None and iteration % every == 0:
            checkpoint.save({"x": x}, dict(meta, iteration=iteration))

    monitor = Monitor(nx, ng, on_iteration)
    # as before nmsm.ipopt: spec.ipopt's "expand" is consumed by the first solve
    options = {"ipopt.constr_viol_tol": 1e-6, "ipopt.mu_strategy": "adaptive",
               "iteration_callback": monitor, "expand": bool(spec.ipopt.pop("expand", False))}
    for k, value in spec.ipopt.items():
        if k != "max_iter":
            options[f"ipopt.{k}"] = value
    options.update(tr.derivatives)
    logger.info("%s: %d variables, %d constraints, %d mesh intervals", name, nx, ng, N)
    t0 = _time.perf_counter()
    solver = nlp_solver(name, tr.nlp, max_iterations=max_iter, tolerance=1e-6,
                        options=options)
    build = tr.derivative_seconds + _time.perf_counter() - t0
    sol = run_ipopt(solver, x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    wall = build + sol.seconds
    if bar is not None:
        bar.close()
    logger.debug("timings %s", {k: v for k, v in sol.stats.items() if k.startswith("t_wall")})
    x, gval = sol.x, sol.g
    # constraint violation in physical units for the residual rows, scaled elsewhere
    viol = np.maximum(0, np.maximum(lbg - gval, gval - ubg))
    report = dict(status=sol.status, success=sol.success, iterations=sol.iterations,
                  objective=sol.objective,
                  max_constraint_violation=float(viol.max()) if len(viol) else 0.0,
                  n_variables=int(nx), n_constraints=int(ng), mesh_intervals=N,
                  wall_time=wall, build_time=build)
    offset = 0
    for kind, count in tr.kinds:
        key = f"max_violation_{kind}"
        report[key] = max(report.get(key, 0.0), float(viol[offset:offset + count].max()))
        offset += count
    logger.info("%s: IPOPT %s after %d iterations, %.1f s, max constraint violation %.2e",
                name, report["status"], report["iterations"], wall,
                report["max_constraint_violation"])
    if not report["success"]:
        if checkpoint is not None:
            checkpoint.save({"x": x}, dict(meta, iteration=monitor.iteration))
        raise SolverError(f"{name}: IPOPT did not converge ({report['status']}, "
                          f"{report['iterations']} iterations, max constraint violation "
                          f"{report['max_constraint_violation']:.2e}); the last iterate is "
                          "not a result" + (f" (checkpoint in {results_dir})" if results_dir
                                            else ""))
    if checkpoint is not None:
        checkpoint.clear()
    return x, report


def unpack(model: TorqueDrivenModel, spec: Problem, tr: Transcription, x, report) -> dict:
    """The solution in physical units: per block (N+1 or N rows), ``T`` (s), ``points``
    (ground, m), ``tau_id`` (inverse-dynamics forces, N m / N), ``metabolic_cost`` and
    the solver ``report``."""
    v, nb = tr.variables, len(model.load_bodies)
    out, offset = {}, 0
    for (key, rows, cols, sc), size in zip(v.blocks, v.sizes):
        out[key] = (x[offset:offset + size].reshape(cols, rows) * sc[None, :]) if rows \
            else np.zeros((cols, 0))
        offset += size
    out["T"] = float(x[offset] * v.final_time_scale) if v.free_time else spec.final_time
    if tr.metabolic_value is not None:
        out["metabolic_cost"] = float(ca.Function("metabolic", [v.z],
                                                  [tr.metabolic_value])(x))
    out["points"] = np.asarray(spec.load_points, dtype=float)
    if spec.moving_points and nb:
        out["points"] = model.ground_points(out["q"], loads_from_reactions(out["G"],
                                                                           out["points"], nb))
    if spec.foot_contact is not None:
        out["tau_id"] = spec.foot_contact.moments(out["q"], out["u"], out["a"])
    else:
        out["tau_id"] = model.moments(out["q"], out["u"], out["a"],
                                      loads_from_reactions(out["G"], out["points"], nb))
    out["report"] = report
    return out


def solve_collocation(model: TorqueDrivenModel, spec: Problem, name, results_dir=None,
                      checkpoint_every=10, resume=True, show_progress=True) -> dict:
    """Build and solve the collocation NLP; return a dict of the solution (physical units,
    :func:`unpack`)."""
    tr = build(model, spec)
    x, report = solve(tr, spec, name, results_dir, checkpoint_every, resume, show_progress)
    return unpack(model, spec, tr, x, report)


def periodic_interpolation(phase, n_knots):
    """(n_nodes, n_knots) matrix: periodic piecewise-linear interpolation at ``phase``
    (in [0, 1]) of values at the knots j / n_knots, j = 0 .. n_knots - 1 (phase 1 = 0)."""
    n_knots = int(n_knots)
    x = (np.asarray(phase, dtype=float) % 1.0) * n_knots
    left = np.floor(x).astype(int) % n_knots
    frac = x - np.floor(x)
    B = np.zeros((len(x), n_knots))
    B[np.arange(len(x)), left] += 1 - frac
    B[np.arange(len(x)), (left + 1) % n_knots] += frac
    return B


def derivative_functions(model, z, TAU, tau_id, cost, g, blocks, sizes, points, N,
                         moving_points=False, node=None):
    """Exact constraint Jacobian and Lagrangian Hessian for IPOPT, assembled per node.

    ``g(z, TAU)`` is affine in the inverse-dynamics forces TAU (nf x N+1) with constant
    coefficients C, so ``dg/dz = dg/dz|TAU + C blockdiag(d tau_k / d x_k) P`` and
    ``H = d2(f, g)/dz2|TAU + P^T blockdiag(d2 (w_k . tau_k) / d x_k^2) P`` with
    ``w = C^T lambda_g``; the per-node blocks come from SX Functions evaluated in a
    threaded map, far cheaper than differentiating the mapped forces through MX.
    ``node``: (jacobian, hessian, variable keys, number of outputs) of another node
    function (the modeled contact: inputs q, u, a; outputs tau and the foot reactions).
    """
    nf, nb = len(model.free), len(model.load_bodies)
    keys, n_out = ("q", "u", "a", "G"), nf
    if node is not None:
        jac, hess, keys, n_out = node
    else:
        jac, hess = model.node_derivatives(moving_points)
    offsets = dict(zip([b[0] for b in blocks], np.cumsum([0] + sizes[:-1])))
    rows = dict((b[0], b[1]) for b in blocks)
    scales = dict((b[0], b[3]) for b in blocks)
    index = []
    for k in range(N + 1):
        for key in keys:
            start = offsets[key] + k * rows[key]
            index += list(range(start, start + rows[key]))
    nd = sum(rows[key] for key in keys)
    nx = z.shape[0]
    P = ca.DM(ca.Sparsity.triplet(nd * (N + 1), nx, list(range(len(index))), index),
              np.ones(len(index)))
    D = np.concatenate([scales[key] for key in keys])
    X = ca.reshape(P @ z, nd, N + 1)
    D_rep = ca.repmat(ca.DM(D), 1, N + 1)
    pts = points if nb else ca.DM(0, N + 1)
    J_nodes = jac.map(N + 1, "thread", 2)(X, pts, D_rep)
    zero_tau = ca.DM.zeros(TAU.shape)
    C = ca.Function("C", [z, TAU], [ca.jacobian(g, ca.vec(TAU))])(ca.DM.zeros(nx), zero_tau)
    C = ca.sparsify(C)
    J_tau = ca.diagcat(*ca.horzsplit(J_nodes, nd)) @ P
    J = ca.Function("J", [z, TAU], [ca.jacobian(g, z)])(z, zero_tau) + C @ J_tau
    p = ca.MX.sym("p", 0)
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", g.shape[0])
    W = ca.reshape(C.T @ lam_g, n_out, N + 1)
    H_nodes = hess.map(N + 1, "thread", 2)(X, pts, D_rep, W)
    H_rest = ca.Function("H", [z, TAU, lam_f, lam_g],
                         [ca.hessian(lam_f * cost + ca.dot(lam_g, g), z)[0]])(z, zero_tau,
                                                                              lam_f, lam_g)
    H = H_rest + P.T @ ca.diagcat(*ca.horzsplit(H_nodes, nd)) @ P
    g_val = ca.Function("g", [z, TAU], [g])(z, tau_id)
    jac_g = ca.Function("nlp_jac_g", [z, p], [g_val, J], ["x", "p"], ["g", "jac_g_x"])
    hess_lag = ca.Function("nlp_hess_l", [z, p, lam_f, lam_g], [ca.triu(H)],
                           ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
    return {"jac_g": jac_g, "hess_lag": hess_lag}


