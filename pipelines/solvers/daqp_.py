"""DAQP backend through DAQP's own API (dual active set; exact for dense small QPs).

Rows are stacked as ``[A; G]`` with ``sense = 5`` (equality) on the first ``ne``. DAQP's
multipliers ``lam`` satisfy ``P z + q + [A; G]^T lam = 0`` and are non-negative on active
upper bounds, which is this package's convention as it stands.

A session holds one ``daqp.Model`` (DAQP's workspace API): the problem is set up once,
and a step only hands the new ``q`` and bounds to ``Model.update`` and calls
``Model.solve``, with the constraint sense reset each time so that every step starts
from the empty active set (the answer does not depend on the steps before it).
"""

from __future__ import annotations

import time

import numpy as np

from hhcctl.errors import SolverError
from hhcctl.pipelines.solvers.base import QPProblem, Solution

NAME = "daqp"
SUPPORTS_SOC = False

_BIG = 1e30

#: DAQP's primal tolerance (its default 1e-6 lets inactive rows be violated by that much;
#: verification wants the limits to 1e-9)
TIGHT = {"primal_tol": 1e-11}

_STATUS = {1: "exitflag 1"}
_EMPTY = np.zeros(0)
_EMPTY.flags.writeable = False


class Session:
    """A DAQP workspace for one problem structure.

    Parameters
    ----------
    problem : QPProblem
    options : dict, optional
        DAQP settings (``primal_tol``, ``eps_prox``, ...); default :data:`TIGHT`, plus a
        forced proximal iteration when ``P`` is singular. Pass ``{}`` for DAQP's own
        defaults.
    """

    def __init__(self, problem: QPProblem, options: dict | None = None):
        import daqp

        if problem.soc:
            raise SolverError("daqp does not handle second-order cones (the circle form); "
                              "use --solver clarabel")
        self._ne = ne = problem.A.shape[0]
        H = np.ascontiguousarray(problem.P, dtype=float)
        M = np.ascontiguousarray(np.vstack([problem.A, problem.G]), dtype=float)
        m = M.shape[0]
        self._sense0 = np.zeros(m, dtype=np.int32)
        self._sense0[:ne] = 5
        self._bu = np.concatenate([problem.b, problem.h]).astype(float)
        self._bl = np.full(m, -_BIG)
        self._bl[:ne] = problem.b
        settings = dict(TIGHT) if options is None else dict(options)
        if options is None and H.size:
            ev = np.linalg.eigvalsh(H)
            if ev[0] <= 1e-8 * max(ev[-1], 1e-300):
                # singular H (the x+/x- form): DAQP's automatic regularisation stalls on
                # it, the forced proximal iteration converges to the exact optimum
                settings["eps_prox"] = 1e-6
        self._model = daqp.Model()
        try:
            self._model.settings = settings
            flag, _t = self._model.setup(H, np.asarray(problem.q, float), M, self._bu,
                                         self._bl, self._sense0.copy())
        except Exception as exc:
            raise SolverError(f"daqp setup failed: {exc}") from exc
        if flag < 0:
            raise SolverError(f"daqp setup failed (exitflag {flag})")

    def solve(self, q: np.ndarray, h: np.ndarray, b: np.ndarray,
              bh: np.ndarray | None = None) -> Solution:
        """Solve for new ``q``, ``h`` and ``b``; ``bh`` is ``[b; h]`` if the caller has it."""
        ne = self._ne
        if bh is None:
            bu = self._bu
            bu[:ne] = b
            bu[ne:] = h
        else:
            bu = bh
        model = self._model
        t0 = time.perf_counter()
        try:
            if ne:
                self._bl[:ne] = b
                model.update(f=q, bupper=bu, blower=self._bl, sense=self._sense0)
            else:
                model.update(f=q, bupper=bu, sense=self._sense0)
            x, _fval, flag, info = model.solve()
        except Exception as exc:
            raise SolverError(f"daqp failed: {exc}") from exc
        elapsed = time.perf_counter() - t0
        lam = info["lam"]
        return Solution(NAME, flag == 1, _STATUS.get(flag) or f"exitflag {flag}", x,
                        lam[:ne] if ne else _EMPTY, lam[ne:] if ne else lam, None,
                        info["iterations"], elapsed, lam)
