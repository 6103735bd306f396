"""One way to build, run and judge an IPOPT problem (CasADi ``nlpsol``).

Every nonlinear program in nmsm (JMP, GCP, NCP, static optimization, the optimal control
problems) goes through these three names:

- :func:`nlp_solver` builds the solver with the project's defaults (MUMPS, no console
  output) plus the caller's tolerance, iteration cap and options;
- :func:`solve` runs it and returns a :class:`Solution` (iterate, objective, constraint
  values, multipliers, IPOPT status, iterations, wall time);
- :func:`check` raises :class:`~nmsm.errors.SolverError` naming the problem when the
  status is not one the caller accepts.

:func:`recorded_solves` collects the solutions of every :func:`solve` inside a block, so
that the time of a library call that solves NLPs internally can be split into IPOPT's
function evaluations (:attr:`Solution.evaluation_seconds`) and the rest.

:class:`Monitor` is the IPOPT iteration callback behind progress bars and periodic
checkpoints of long runs (hand-written: a CasADi ``Callback`` subclass is the only way
to receive IPOPT's iterates).
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .errors import SolverError

DEFAULT_OPTIONS = {"ipopt.linear_solver": "mumps", "ipopt.print_level": 0,
                   "ipopt.sb": "yes", "print_time": False}
# statuses whose iterate is a solution
CONVERGED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
#: CasADi's wall-time statistics of the NLP's functions (objective, constraints, their
#: derivatives, the Hessian of the Lagrangian), recorded by every nlpsol run
EVALUATION_STATS = ("t_wall_nlp_f", "t_wall_nlp_g", "t_wall_nlp_grad", "t_wall_nlp_grad_f",
                    "t_wall_nlp_jac_g", "t_wall_nlp_hess_l")
#: the lists :func:`recorded_solves` is filling
_RECORDS: list = []


def nlp_solver(name: str, nlp: dict, *, max_iterations: int | None = None,
               tolerance: float | None = None, verbose: bool = False,
               options: dict | None = None) -> ca.Function:
    """``ca.nlpsol(name, "ipopt", nlp, options)`` with :data:`DEFAULT_OPTIONS`;
    ``max_iterations`` and ``tolerance`` set ``ipopt.max_iter`` / ``ipopt.tol``,
    ``verbose`` prints IPOPT's iteration log; ``options`` (CasADi names, e.g.
    ``"ipopt.mu_strategy"``) override everything."""
    opts = dict(DEFAULT_OPTIONS)
    if verbose:
        opts["ipopt.print_level"] = 5
    if max_iterations is not None:
        opts["ipopt.max_iter"] = int(max_iterations)
    if tolerance is not None:
        opts["ipopt.tol"] = float(tolerance)
    opts.update(options or {})
    return ca.nlpsol(name, "ipopt", nlp, opts)


@dataclass
class Solution:
    """What one IPOPT run returned (numpy arrays; ``seconds``: wall time of the run)."""
    x: np.ndarray
    objective: float
    g: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    status: str
    iterations: int
    success: bool
    seconds: float
    stats: dict = field(default_factory=dict, repr=False)

    @property
    def converged(self) -> bool:
        return self.status in CONVERGED

    @property
    def evaluation_seconds(self) -> float:
        """Wall time (s) of the run spent evaluating the NLP's functions and derivatives
        (CasADi's ``t_wall_nlp_*`` statistics, :data:`EVALUATION_STATS`); the rest of
        :attr:`seconds` is IPOPT's own work (linear solver, line search) and the iteration
        callback."""
        return float(sum(self.stats.get(key, 0.0) for key in EVALUATION_STATS))


@contextmanager
def recorded_solves():
    """``with recorded_solves() as solves:`` every :func:`solve` inside the block appends
    ``(solver name, Solution)`` to the list ``solves``, in the order they ran."""
    record = []
    _RECORDS.append(record)
    try:
        yield record
    finally:
        _RECORDS.remove(record)


def solve(solver: ca.Function, **arguments) -> Solution:
    """Run ``solver(**arguments)`` (x0, lbx, ubx, lbg, ubg, p, lam_x0, lam_g0)."""
    start = time.perf_counter()
    out = solver(**arguments)
    seconds = time.perf_counter() - start
    stats = solver.stats()
    vector = lambda v: np.asarray(v, float).ravel()  # noqa: E731
    solution = Solution(vector(out["x"]), float(out["f"]), vector(out["g"]),
                        vector(out["lam_x"]), vector(out["lam_g"]), str(stats["return_status"]),
                        int(stats["iter_count"]), bool(stats["success"]), seconds, stats)
    for record in _RECORDS:
        record.append((solver.name(), solution))
    return solution


def check(solution: Solution, name: str, accept=CONVERGED, detail: str = "") -> Solution:
    """``solution`` when its status is in ``accept``; otherwise SolverError naming the
    problem, the status and the iterations (plus ``detail``)."""
    if solution.status not in accept:
        raise SolverError(f"{name}: IPOPT did not converge ({solution.status}, "
                          f"{solution.iterations} iterations{detail})")
    return solution


class Monitor(ca.Callback):
    """IPOPT iteration callback: ``on_iteration(iteration, x, objective)`` after every
    iteration (progress bars, periodic checkpoints). Pass it as the
    ``"iteration_callback"`` option; ``nx``/``ng``: numbers of variables and constraints."""

    def __init__(self, nx: int, ng: int, on_iteration):
        ca.Callback.__init__(self)
        self.nx, self.ng, self.on_iteration = int(nx), int(ng), on_iteration
        self.iteration = 0
        self.construct("nmsm_ipopt_monitor", {})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "ret"

    def get_sparsity_in(self, i):
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.scalar()
        if name in ("x", "lam_x"):
            return ca.Sparsity.dense(self.nx)
        if name in ("g", "lam_g"):
            return ca.Sparsity.dense(self.ng)
        return ca.Sparsity(0, 0)

    def eval(self, arg):
        self.iteration += 1
        self.on_iteration(self.iteration, np.asarray(arg[0]).ravel(), float(arg[1]))
        return [0]
