"""Clarabel backend through Clarabel's own API (the only backend with cones).

The problem is stacked in Clarabel's form ``A_c z + s = b_c, s in K`` with
``K = {0}^ne x R+^ni x SOC...``; a cone ``||z[idx]|| <= r`` becomes the rows
``s = (r, z[idx])``. A session keeps one solver and changes ``q`` and ``b`` through
Clarabel's update API, so repeated steps skip the symbolic setup.
"""

from __future__ import annotations

import time

import numpy as np

from hhcctl.errors import SolverError
from hhcctl.pipelines.solvers.base import QPProblem, Solution

NAME = "clarabel"
SUPPORTS_SOC = True

#: tighter than Clarabel's own defaults (1e-8) so the limits hold to 1e-9 after the fact
TIGHT = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10,
         "tol_ktratio": 1e-8, "presolve_enable": False, "max_iter": 200}


class Session:
    """A Clarabel solver for one problem structure.

    Parameters
    ----------
    problem : QPProblem
    options : dict, optional
        Clarabel settings (attribute names of ``clarabel.DefaultSettings``); default
        :data:`TIGHT`. Pass ``{}`` for Clarabel's own defaults.
    """

    def __init__(self, problem: QPProblem, options: dict | None = None):
        import clarabel
        import scipy.sparse as sp

        self._clarabel = clarabel
        ne, ni = problem.A.shape[0], problem.G.shape[0]
        nz = problem.nz
        blocks = [problem.A, problem.G]
        self._soc_rows = []
        for idx, _radius in problem.soc:
            rows = np.zeros((len(idx) + 1, nz))
            rows[np.arange(1, len(idx) + 1), idx] = -1.0
            blocks.append(rows)
        Ac = np.vstack(blocks) if blocks else np.zeros((0, nz))
        self._ne, self._ni = ne, ni
        self._soc_sizes = [len(idx) + 1 for idx, _ in problem.soc]
        self._soc_b = np.concatenate([np.r_[r, np.zeros(len(idx))] for idx, r in problem.soc]) \
            if problem.soc else np.zeros(0)
        cones = []
        if ne:
            cones.append(clarabel.ZeroConeT(ne))
        if ni:
            cones.append(clarabel.NonnegativeConeT(ni))
        cones += [clarabel.SecondOrderConeT(k) for k in self._soc_sizes]
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        for key, value in (TIGHT if options is None else options).items():
            setattr(settings, key, value)
        P = sp.csc_matrix(np.triu(problem.P))
        self._Ac = sp.csc_matrix(Ac)
        self._P = P
        self._cones = cones
        self._settings = settings
        self._solver = None
        self._b_all = np.concatenate([problem.b, problem.h, self._soc_b])

    def solve(self, q: np.ndarray, h: np.ndarray, b: np.ndarray, bh=None) -> Solution:
        """Solve for new ``q``, ``h`` and ``b`` (same matrices)."""
        clarabel = self._clarabel
        bc = self._b_all
        bc[:self._ne] = b
        bc[self._ne:self._ne + self._ni] = h
        t0 = time.perf_counter()
        try:
            if self._solver is None:
                self._solver = clarabel.DefaultSolver(self._P, np.asarray(q, float), self._Ac,
                                                      bc, self._cones, self._settings)
            else:
                self._solver.update(q=np.asarray(q, float), b=bc)
            sol = self._solver.solve()
        except BaseException as exc:  # Clarabel raises plain exceptions from Rust
            raise SolverError(f"clarabel failed: {exc}") from exc
        elapsed = time.perf_counter() - t0
        status = str(sol.status)
        # "AlmostSolved" is left to the independent verification to accept or reject
        found = sol.status in (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved)
        y = np.asarray(sol.z, dtype=float)
        ne, ni = self._ne, self._ni
        y_soc, k = [], ne + ni
        for size in self._soc_sizes:
            y_soc.append(y[k:k + size].copy())
            k += size
        return Solution(solver=NAME, found=bool(found), status=status,
                        z=np.asarray(sol.x, dtype=float), y_eq=y[:ne].copy(),
                        y_ineq=y[ne:ne + ni].copy(), y_soc=y_soc,
                        iterations=int(sol.iterations), solve_time_s=elapsed)
