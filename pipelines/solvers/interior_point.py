"""Built-in dense primal-dual interior point (Mehrotra predictor-corrector).

Like the source paper's own solver: small, dense, no dependency beyond numpy. Solves

    min 1/2 z^T P z + q^T z   s.t.   A z = b,   G z + s = h,   s >= 0

Each iteration eliminates the slacks and solves the dense augmented KKT system
``[[P, A^T, G^T], [A, 0, 0], [G, 0, -S/Lambda]]`` twice: once for the affine (predictor)
direction, once for the centred, second-order corrected direction with centring
``sigma = (mu_aff / mu)^3``. The augmented form (rather than the reduced
``P + G^T (Lambda/S) G``) stays well conditioned when the x+/x- form's degenerate
constraints drive ``lambda/s`` over many decades.
"""

from __future__ import annotations

import time

import numpy as np

from hhcctl.errors import SolverError
from hhcctl.pipelines.solvers.base import QPProblem, Solution

NAME = "interior-point"
SUPPORTS_SOC = False


def _step_to_boundary(v: np.ndarray, dv: np.ndarray) -> float:
    neg = dv < 0
    if not neg.any():
        return np.inf
    return float(np.min(-v[neg] / dv[neg]))


class Session:
    """The interior point for one problem structure.

    Parameters
    ----------
    problem : QPProblem
    options : dict, optional
        ``tol`` (relative residuals, default 1e-11), ``max_iter`` (default 60).
    """

    def __init__(self, problem: QPProblem, options: dict | None = None):
        if problem.soc:
            raise SolverError("the built-in interior point does not handle second-order "
                              "cones (the circle form); use --solver clarabel")
        opts = dict(options or {})
        self.tol = float(opts.get("tol", 1e-11))
        self.max_iter = int(opts.get("max_iter", 60))
        self._p = problem

    def solve(self, q: np.ndarray, h: np.ndarray, b: np.ndarray, bh=None) -> Solution:
        t0 = time.perf_counter()
        P, A, G = self._p.P, self._p.A, self._p.G
        nz, ne, ni = P.shape[0], A.shape[0], G.shape[0]
        # scale the objective to O(1): the constraint rows are O(1) already
        obj = max(1.0, float(np.abs(P).max(initial=0.0)), float(np.abs(q).max(initial=0.0)))
        P = P / obj
        q = np.asarray(q, float) / obj
        h = np.asarray(h, float)
        b = np.asarray(b, float)
        n_all = nz + ne + ni
        K = np.zeros((n_all, n_all))
        K[:nz, :nz] = P + 1e-14 * np.eye(nz)
        K[:nz, nz:nz + ne] = A.T
        K[nz:nz + ne, :nz] = A
        K[:nz, nz + ne:] = G.T
        K[nz + ne:, :nz] = G
        # tiny regularisation keeps K regular when A is rank deficient
        K[nz:nz + ne, nz:nz + ne] = -1e-14 * np.eye(ne)
        diag = np.arange(nz + ne, n_all)
        scale = 1.0 + max(np.abs(q).max(initial=0.0), np.abs(h).max(initial=0.0),
                          np.abs(b).max(initial=0.0))

        def newton(D, r_d, r_p, r_e):
            # augmented (unreduced) system: well conditioned even when s/lambda spans decades
            K[diag, diag] = -D
            rhs = np.concatenate([-r_d, -r_p, r_e])
            try:
                sol = np.linalg.solve(K, rhs)
            except np.linalg.LinAlgError:
                sol = np.linalg.lstsq(K, rhs, rcond=None)[0]
            return sol[:nz], sol[nz:nz + ne], sol[nz + ne:]

        # start: a least-squares point, slacks pushed inside
        z, nu, _ = newton(np.ones(ni), q, -b, h)
        s = h - G @ z
        s = s + max(0.0, -s.min(initial=0.0)) + 1.0
        lam = np.ones(ni)
        status, it = "max_iter", 0
        for it in range(1, self.max_iter + 1):
            r_d = P @ z + q + A.T @ nu + G.T @ lam
            r_p = A @ z - b
            r_i = G @ z + s - h
            mu = float(s @ lam) / ni if ni else 0.0
            res = max(np.abs(r_d).max(initial=0.0), np.abs(r_p).max(initial=0.0),
                      np.abs(r_i).max(initial=0.0))
            if res <= self.tol * scale and mu <= self.tol * scale:
                status = "solved"
                break
            D = s / lam
            # predictor
            r_c = s * lam
            dz, dnu, dlam = newton(D, r_d, r_p, -r_i + r_c / lam)
            ds = -(r_c + s * dlam) / lam
            a_aff = min(1.0, _step_to_boundary(s, ds), _step_to_boundary(lam, dlam))
            mu_aff = float((s + a_aff * ds) @ (lam + a_aff * dlam)) / ni if ni else 0.0
            sigma = (mu_aff / mu) ** 3 if mu > 0 else 0.0
            # corrector
            r_c = s * lam + ds * dlam - sigma * mu
            dz, dnu, dlam = newton(D, r_d, r_p, -r_i + r_c / lam)
            ds = -(r_c + s * dlam) / lam
            a = min(1.0, 0.99 * min(_step_to_boundary(s, ds), _step_to_boundary(lam, dlam)))
            z = z + a * dz
            nu = nu + a * dnu
            lam = np.maximum(lam + a * dlam, 1e-30)
            s = np.maximum(s + a * ds, 1e-30)
            if not (np.all(np.isfinite(z)) and np.all(np.isfinite(lam))):
                status = "diverged"
                break
        elapsed = time.perf_counter() - t0
        return Solution(solver=NAME, found=status == "solved", status=status, z=z,
                        y_eq=nu * obj, y_ineq=lam * obj, iterations=it, solve_time_s=elapsed)
