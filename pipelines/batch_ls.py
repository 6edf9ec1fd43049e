"""Batch least squares identification of T with an intercept: ``F = F0 + T gamma``.

Each load row is its own regression on the same design ``X = [1, gamma]``; with
``weighted=True`` row i weights point j by ``1 / var_ij`` (the measured variance of that
coefficient's mean), which is the maximum-likelihood estimate when the points differ in
noise. Standard errors are scaled by the reduced chi-square of each row, so they stay
honest when the measured variances are off by a common factor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hhcctl.errors import InputError

__all__ = ["BatchResult", "batch_identify"]


@dataclass
class BatchResult:
    """T identified by (weighted) batch least squares.

    Attributes
    ----------
    T : ndarray, shape (m, n)
        Load units per deg.
    F0 : ndarray, shape (m,)
        Intercept: the loads at gamma = 0.
    std_error : ndarray, shape (m, n)
        Standard error of each entry of T.
    F0_std_error : ndarray, shape (m,)
    residuals : ndarray, shape (N, m)
        ``F - F0 - gamma T^T``.
    loo_residuals : ndarray, shape (N, m)
        Leave-one-out prediction errors (each point predicted by the fit without it).
    leverage : ndarray, shape (N,)
        Diagonal of the (unweighted) hat matrix.
    cov_unscaled : ndarray, shape (m, n+1, n+1)
        ``(X^T W_i X)^-1`` per row (identical rows when unweighted).
    sigma2 : ndarray, shape (m,)
        Residual variance (reduced chi-square when weighted) per row.
    dof : int
        Degrees of freedom N - n - 1.
    weighted : bool
    """

    T: np.ndarray
    F0: np.ndarray
    std_error: np.ndarray
    F0_std_error: np.ndarray
    residuals: np.ndarray
    loo_residuals: np.ndarray
    leverage: np.ndarray
    cov_unscaled: np.ndarray
    sigma2: np.ndarray
    dof: int
    weighted: bool


def batch_identify(gamma: np.ndarray, F: np.ndarray, variance: np.ndarray | None = None,
                   *, weighted: bool = False) -> BatchResult:
    """Fit ``F_j = F0 + T gamma_j`` by least squares.

    Parameters
    ----------
    gamma : ndarray, shape (N, n)
        Control vectors, deg.
    F : ndarray, shape (N, m)
        Measured load coefficients.
    variance : ndarray, shape (N, m), optional
        Variance of each measured coefficient (load units^2); needed when ``weighted``.
    weighted : bool
        Weight by ``1 / variance``.

    Returns
    -------
    BatchResult

    Raises
    ------
    InputError
        Shapes disagree, or weighting is asked for without positive variances.
    """
    gamma = np.asarray(gamma, dtype=float)
    F = np.asarray(F, dtype=float)
    if gamma.ndim != 2 or F.ndim != 2 or gamma.shape[0] != F.shape[0]:
        raise InputError(f"gamma {gamma.shape} and F {F.shape} must be (N, n) and (N, m)")
    N, n = gamma.shape
    m = F.shape[1]
    X = np.hstack([np.ones((N, 1)), gamma])
    if weighted:
        if variance is None:
            raise InputError("weighted least squares needs the measured variances")
        variance = np.asarray(variance, dtype=float)
        if variance.shape != F.shape or not np.all(variance > 0):
            raise InputError("variances must be positive and shaped like F")
        W = 1.0 / variance                                   # (N, m)
    else:
        W = np.ones_like(F)
    # per-row normal equations, all rows at once
    G = np.einsum("ji,jk,jl->ikl", W, X, X)                  # (m, n+1, n+1)
    b = np.einsum("ji,jk,ji->ik", W, X, F)                   # (m, n+1)
    cov = np.linalg.inv(G)
    beta = np.einsum("ikl,il->ik", cov, b)                   # (m, n+1)
    resid = F - X @ beta.T
    dof = N - (n + 1)
    if dof > 0:
        sigma2 = np.einsum("ji,ji->i", W, resid ** 2) / dof
    else:
        sigma2 = np.full(m, np.nan)
    diag = np.einsum("ikk->ik", cov)                          # (m, n+1)
    se = np.sqrt(np.maximum(sigma2[:, None] * diag, 0.0))
    # leave-one-out errors from the hat matrix of each row: e_j / (1 - h_jj)
    H = np.einsum("jk,ikl,jl->ij", X, cov, X) * W.T          # (m, N)
    with np.errstate(divide="ignore", invalid="ignore"):
        loo = resid / (1.0 - H.T)
    lev = np.einsum("jk,kl,jl->j", X, np.linalg.pinv(X.T @ X), X)
    return BatchResult(T=beta[:, 1:], F0=beta[:, 0], std_error=se[:, 1:],
                       F0_std_error=se[:, 0], residuals=resid, loo_residuals=loo,
                       leverage=lev, cov_unscaled=cov, sigma2=sigma2, dof=dof,
                       weighted=bool(weighted))
