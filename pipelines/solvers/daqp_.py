"""DAQP backend through DAQP's own API (dual active set; exact for dense small QPs).

Rows are stacked as ``[A; G]`` with ``sense = 5`` (equality) on the first ``ne``. DAQP's
multipliers ``lam`` satisfy ``P z + q + [A; G]^T lam = 0`` and are non-negative on active
upper bounds, which is this package's convention as it stands.
"""

from __future__ import annotations

import time

import numpy as np

from hhcctl.errors import SolverError
from hhcctl.pipelines.solvers.base import QPProblem, Solution

NAME = "daqp"
SUPPORTS_SOC = False

_BIG = 1e30


class Session:
    """A DAQP setup for one problem structure.

    Parameters
    ----------
    problem : QPProblem
    options : dict, optional
        Keyword settings of ``daqp.solve`` (``primal_tol``, ``eps_prox``, ...).
    """

    def __init__(self, problem: QPProblem, options: dict | None = None):
        import daqp

        if problem.soc:
            raise SolverError("daqp does not handle second-order cones (the circle form); "
                              "use --solver clarabel")
        self._daqp = daqp
        self._ne = problem.A.shape[0]
        self._H = np.ascontiguousarray(problem.P, dtype=float)
        self._M = np.ascontiguousarray(np.vstack([problem.A, problem.G]), dtype=float)
        m = self._M.shape[0]
        self._sense = np.zeros(m, dtype=np.int32)
        self._sense[:self._ne] = 5
        self._bu = np.empty(m)
        self._bl = np.full(m, -_BIG)
        self._options = dict(options or {})
        if options is None and self._H.size:
            ev = np.linalg.eigvalsh(self._H)
            if ev[0] <= 1e-8 * max(ev[-1], 1e-300):
                # singular H (the x+/x- form): DAQP's automatic regularisation stalls on
                # it, the forced proximal iteration converges to the exact optimum
                self._options["eps_prox"] = 1e-6

    def solve(self, q: np.ndarray, h: np.ndarray, b: np.ndarray) -> Solution:
        ne = self._ne
        self._bu[:ne] = b
        self._bu[ne:] = h
        self._bl[:ne] = b
        t0 = time.perf_counter()
        try:
            x, _fval, flag, info = self._daqp.solve(self._H, np.asarray(q, float), self._M,
                                                    self._bu, self._bl, self._sense,
                                                    **self._options)
        except Exception as exc:
            raise SolverError(f"daqp failed: {exc}") from exc
        elapsed = time.perf_counter() - t0
        lam = np.asarray(info["lam"], dtype=float)
        return Solution(solver=NAME, found=flag == 1, status=f"exitflag {flag}",
                        z=np.asarray(x, dtype=float), y_eq=lam[:ne], y_ineq=lam[ne:],
                        iterations=int(info.get("iterations", 0)), solve_time_s=elapsed)
