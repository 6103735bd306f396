"""nmsm.ipopt: the one IPOPT helper, checked on problems with known solutions."""
import casadi as ca
import numpy as np
import pytest

from nmsm import ipopt
from nmsm.errors import SolverError


def test_constrained_quadratic_has_its_analytical_solution():
    # min (x-1)^2 + (y-2)^2  s.t. x + y = 1  ->  x = 0, y = 1, multiplier 2
    x = ca.MX.sym("x", 2)
    solver = ipopt.nlp_solver("quadratic", {"x": x, "f": (x[0] - 1) ** 2 + (x[1] - 2) ** 2,
                                            "g": x[0] + x[1]}, tolerance=1e-10)
    sol = ipopt.check(ipopt.solve(solver, x0=[5, 5], lbg=1, ubg=1), "quadratic")
    np.testing.assert_allclose(sol.x, [0, 1], atol=1e-8)
    assert sol.objective == pytest.approx(2.0, abs=1e-8)
    assert abs(sol.lam_g[0]) == pytest.approx(2.0, abs=1e-6)
    assert sol.converged and sol.status == "Solve_Succeeded" and sol.iterations >= 1


def test_iteration_cap_is_refused_and_named():
    x = ca.MX.sym("x", 2)
    rosenbrock = (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2
    solver = ipopt.nlp_solver("rosenbrock", {"x": x, "f": rosenbrock}, max_iterations=2)
    sol = ipopt.solve(solver, x0=[-1.2, 1])
    assert sol.status == "Maximum_Iterations_Exceeded" and not sol.converged
    with pytest.raises(SolverError, match=r"rosenbrock: IPOPT did not converge "
                                          r"\(Maximum_Iterations_Exceeded, 2 iterations"):
        ipopt.check(sol, "rosenbrock")
    assert ipopt.check(sol, "rosenbrock", accept=("Maximum_Iterations_Exceeded",)) is sol


def test_monitor_sees_every_iteration_and_the_iterates():
    seen = []
    x = ca.MX.sym("x", 2)
    rosenbrock = (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2
    monitor = ipopt.Monitor(2, 0, lambda k, xk, f: seen.append((k, xk.copy(), f)))
    solver = ipopt.nlp_solver("rosenbrock", {"x": x, "f": rosenbrock}, tolerance=1e-12,
                              options={"iteration_callback": monitor})
    sol = ipopt.check(ipopt.solve(solver, x0=[-1.2, 1]), "rosenbrock")
    np.testing.assert_allclose(sol.x, [1, 1], atol=1e-6)
    # IPOPT calls back once per iteration, plus once for the starting point
    assert len(seen) == sol.iterations + 1 and [k for k, _, _ in seen] == \
        list(range(1, len(seen) + 1))
    np.testing.assert_allclose(seen[0][1], [-1.2, 1])
    assert seen[-1][2] == pytest.approx(sol.objective, abs=1e-12)


def test_options_override_the_defaults():
    x = ca.MX.sym("x")
    solver = ipopt.nlp_solver("q", {"x": x, "f": (x - 3) ** 2},
                              options={"ipopt.max_iter": 0})
    assert ipopt.solve(solver, x0=0).status == "Maximum_Iterations_Exceeded"


class _SlowSquare(ca.Callback):
    """f(x) = (x - 3)^2, sleeping ``pause`` s per evaluation (derivatives by finite differences)."""

    def __init__(self, pause):
        ca.Callback.__init__(self)
        self.pause = pause
        self.construct("slow_square", {"enable_fd": True})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 1

    def eval(self, arg):
        import time

        time.sleep(self.pause)
        return [(arg[0] - 3) ** 2]


def test_evaluation_seconds_count_the_time_inside_the_problem_functions():
    slow = _SlowSquare(0.005)
    x = ca.MX.sym("x")
    solver = ipopt.nlp_solver("slow", {"x": x, "f": slow(x)},
                              options={"ipopt.hessian_approximation": "limited-memory"})
    with ipopt.recorded_solves() as solves:
        sol = ipopt.solve(solver, x0=[0.0])
        with ipopt.recorded_solves() as inner:
            again = ipopt.solve(solver, x0=[1.0])
    ipopt.solve(solver, x0=[2.0])                        # outside both blocks: not recorded
    assert sol.x[0] == pytest.approx(3.0, abs=1e-4)
    assert [name for name, _ in solves] == ["slow", "slow"] and solves[1][1] is again
    assert [s for _, s in inner] == [again]
    # every objective evaluation sleeps 5 ms: at least that much is counted, and the
    # function time is part of the run's wall time
    assert sol.evaluation_seconds >= 0.005 * sol.stats["n_call_nlp_f"] > 0
    assert sol.evaluation_seconds <= sol.seconds
