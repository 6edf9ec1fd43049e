"""Any solver qpsolvers has installed, by name (``qpsolvers:osqp``, ``qpsolvers:piqp``...).

qpsolvers' duals follow ``L = f + z^T (G x - h) + y^T (A x - b)``, the same convention as
this package. By default each solver gets tolerances tight enough for the controller's
verification (limits to 1e-9); pass ``options={}`` to run a solver at its own defaults
(first-order solvers such as OSQP then return answers that verification rejects).
"""

from __future__ import annotations

import time
import warnings
from types import SimpleNamespace

import numpy as np

from hhcctl.errors import SolverError
from hhcctl.pipelines.solvers.base import QPProblem, Solution

SUPPORTS_SOC = False

TIGHT: dict[str, dict] = {
    "osqp": {"eps_abs": 1e-11, "eps_rel": 1e-11, "polish": True, "max_iter": 200000},
    "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
    "piqp": {"eps_abs": 1e-11, "eps_rel": 1e-11},
    "proxqp": {"eps_abs": 1e-11},
    "daqp": {"eps_prox": 1e-6},   # forced proximal: exact also for the singular x+/x- H
    "quadprog": {},
    "scs": {"eps_abs": 1e-10, "eps_rel": 1e-10},
    "ecos": {"abstol": 1e-10, "reltol": 1e-10, "feastol": 1e-10},
    "cvxopt": {"abstol": 1e-11, "reltol": 1e-11, "feastol": 1e-11},
}


class _Session:
    solver = ""

    def __init__(self, problem: QPProblem, options: dict | None = None):
        if problem.soc:
            raise SolverError(f"qpsolvers:{self.solver} does not handle second-order cones "
                              "(the circle form); use --solver clarabel")
        self._p = problem
        self._options = TIGHT.get(self.solver, {}) if options is None else dict(options)

    def solve(self, q: np.ndarray, h: np.ndarray, b: np.ndarray, bh=None) -> Solution:
        import qpsolvers

        p = self._p
        prob = qpsolvers.Problem(p.P, np.asarray(q, float),
                                 p.G if p.G.shape[0] else None, h if p.G.shape[0] else None,
                                 p.A if p.A.shape[0] else None, b if p.A.shape[0] else None)
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                # dense matrices are the right input here; the conversion note is noise
                warnings.simplefilter("ignore")
                sol = qpsolvers.solve_problem(prob, solver=self.solver, **self._options)
        except Exception as exc:
            raise SolverError(f"qpsolvers:{self.solver} failed: {exc}") from exc
        elapsed = time.perf_counter() - t0
        found = bool(sol.found) and sol.x is not None
        extras = sol.extras or {}
        iterations = 0
        for key in ("iter", "iterations", "n_iter"):
            v = extras.get(key) if isinstance(extras, dict) else None
            if isinstance(v, (int, np.integer)):
                iterations = int(v)
        info = extras.get("info") if isinstance(extras, dict) else None
        if not iterations and info is not None:
            for key in ("iter", "iterations", "iter_count"):
                v = getattr(info, key, None)
                if isinstance(v, (int, np.integer)):
                    iterations = int(v)
                    break
        none_or = (lambda a, k: None if a is None or k == 0 else np.asarray(a, float))
        return Solution(solver=f"qpsolvers:{self.solver}", found=found,
                        status="found" if found else "not found",
                        z=None if sol.x is None else np.asarray(sol.x, float),
                        y_eq=none_or(sol.y, p.A.shape[0]) if p.A.shape[0] else np.zeros(0),
                        y_ineq=none_or(sol.z, p.G.shape[0]) if p.G.shape[0] else np.zeros(0),
                        iterations=iterations, solve_time_s=elapsed)


def for_solver(name: str) -> SimpleNamespace:
    """A backend object (``NAME``, ``SUPPORTS_SOC``, ``Session``) for one qpsolvers solver."""
    session = type(f"Session_{name}", (_Session,), {"solver": name})
    return SimpleNamespace(NAME=f"qpsolvers:{name}", SUPPORTS_SOC=False, Session=session)
