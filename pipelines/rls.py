"""Recursive least squares identification of T on increments (the source paper's Eq. (2)).

The quasi-static model is ``F_{k+1} = F_k + T (gamma_{k+1} - gamma_k)`` (Eq. (1)); with
``dF_k = F_k - F_{k-1}`` and ``dg_k = gamma_k - gamma_{k-1}`` every step updates

    K_{k+1} = dg_k^T P_k / (alpha + dg_k^T P_k dg_k)
    T_{k+1} = T_k + (dF_k - T_k dg_k) K_{k+1}
    P_{k+1} = P_k (I - dg_k K_{k+1}) / alpha            (textbook, the default)
    P_{k+1} = P_k (I / alpha - dg_k K_{k+1})            (Eq. (2) as printed)

The textbook form is exponentially weighted least squares: after N steps
``P_N^-1 = alpha^N P_0^-1 + sum_k alpha^(N-k) dg_k dg_k^T``. The printed form divides only
the first term by alpha, so for alpha < 1 its P is not the inverse of any weighted
information matrix (it grows in the excited directions as well); both agree at alpha = 1.

Continuing from a prior (:func:`rls_continue`, ``hhcctl identify --prior`` and the loop's
update after every step) runs the same recursion on absolute points with the intercept
as one more parameter: regressor ``x = [1, gamma]``, parameters ``Theta = [F0, T]``,
``P`` the (n+1) x (n+1) covariance scale of both. Eq. (2) on increments is the special case
that eliminates F0 by differencing; with the prior's F0 at hand the absolute form needs
no differencing (which would correlate the noise of neighbouring increments), and at
alpha = 1, started from the batch fit's ``(X^T X)^-1``, it reproduces the batch fit over
all points exactly (tested). The residual sum of squares is carried along in the same
recursion (``S <- alpha S + alpha e^2 / (alpha + x^T P x)`` with ``e`` the a-priori error), so
the noise variance and standard errors stay current without the old points.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hhcctl.errors import InputError

__all__ = ["RlsResult", "RlsContinued", "IncrementUpdate", "rls_identify", "rls_step",
           "rls_continue", "rls_increment"]

_FORMS = ("textbook", "printed")


@dataclass
class RlsResult:
    """T identified by recursive least squares.

    Attributes
    ----------
    T : ndarray, shape (m, n)
        Transfer matrix, load units per deg.
    P : ndarray, shape (n, n)
        Final covariance matrix (deg^-2).
    residuals : ndarray, shape (N-1, m)
        A-priori prediction errors ``dF_k - T_{k-1} dg_k`` of each increment.
    forgetting : float
    p0 : float
    form : str
    history : list of ndarray
        T after each step (only when asked for).
    """

    T: np.ndarray
    P: np.ndarray
    residuals: np.ndarray
    forgetting: float
    p0: float
    form: str
    history: list = field(default_factory=list)


def rls_step(T: np.ndarray, P: np.ndarray, dgamma: np.ndarray, dF: np.ndarray,
             alpha: float = 1.0, form: str = "textbook") -> tuple[np.ndarray, np.ndarray]:
    """One update of Eq. (2).

    Parameters
    ----------
    T : ndarray, shape (m, n)
    P : ndarray, shape (n, n)
    dgamma : ndarray, shape (n,)
        Control increment, deg.
    dF : ndarray, shape (m,)
        Load increment.
    alpha : float
        Forgetting factor, 0 < alpha <= 1.
    form : {"textbook", "printed"}

    Returns
    -------
    T, P : ndarray
        The updated matrices (new arrays).
    """
    Pg = P @ dgamma
    K = (dgamma @ P) / (alpha + dgamma @ Pg)          # row vector, shape (n,)
    T = T + np.outer(dF - T @ dgamma, K)
    if form == "textbook":
        P = (P - np.outer(Pg, K)) / alpha
    else:
        P = P / alpha - np.outer(Pg, K)
    # keep P symmetric against round-off drift over many steps
    return T, 0.5 * (P + P.T)


def rls_identify(gamma: np.ndarray, F: np.ndarray, *, forgetting: float = 1.0,
                 p0: float = 1.0e6, form: str = "textbook", T0: np.ndarray | None = None,
                 keep_history: bool = False) -> RlsResult:
    """Identify T from an ordered sequence of (gamma, F) points.

    Parameters
    ----------
    gamma : ndarray, shape (N, n)
        Control vectors, deg, in recording-time order.
    F : ndarray, shape (N, m)
        Load coefficient vectors measured at those controls.
    forgetting : float
        alpha of Eq. (2), 0 < alpha <= 1.
    p0 : float
        Initial covariance ``P_0 = p0 * I`` (deg^-2); large means little prior trust in T0.
    form : {"textbook", "printed"}
        Covariance update; see the module docstring.
    T0 : ndarray, shape (m, n), optional
        Initial T (zeros by default).
    keep_history : bool
        Keep T after every step.

    Returns
    -------
    RlsResult
    """
    gamma = np.asarray(gamma, dtype=float)
    F = np.asarray(F, dtype=float)
    if gamma.ndim != 2 or F.ndim != 2 or gamma.shape[0] != F.shape[0]:
        raise InputError(f"gamma {gamma.shape} and F {F.shape} must be (N, n) and (N, m)")
    if not 0.0 < forgetting <= 1.0:
        raise InputError(f"forgetting factor must be in (0, 1], got {forgetting}")
    if not p0 > 0.0:
        raise InputError(f"P0 must be positive, got {p0}")
    if form not in _FORMS:
        raise InputError(f"RLS form must be one of {', '.join(_FORMS)}, got {form!r}")
    n, m = gamma.shape[1], F.shape[1]
    T = np.zeros((m, n)) if T0 is None else np.array(T0, dtype=float)
    P = p0 * np.eye(n)
    dG = np.diff(gamma, axis=0)
    dF = np.diff(F, axis=0)
    residuals = np.empty_like(dF)
    history = []
    # the recursion is inherently sequential over identification steps (tens, not samples)
    for k in range(dG.shape[0]):
        residuals[k] = dF[k] - T @ dG[k]
        T, P = rls_step(T, P, dG[k], dF[k], forgetting, form)
        if keep_history:
            history.append(T.copy())
    return RlsResult(T=T, P=P, residuals=residuals, forgetting=float(forgetting),
                     p0=float(p0), form=form, history=history)


@dataclass
class RlsContinued:
    """The state after continuing RLS from a prior with new absolute points.

    Attributes
    ----------
    T : ndarray, shape (m, n)
        Load units per deg.
    F0 : ndarray, shape (m,)
        Loads at zero control.
    P : ndarray, shape (n+1, n+1)
        Covariance scale of ``[F0, T]`` (intercept first), deg^-2 in the T block.
    sse : ndarray, shape (m,)
        Exponentially weighted residual sum of squares per row.
    weight : float
        Exponentially weighted number of points (the effective sample size).
    residuals : ndarray, shape (N, m)
        A-priori errors ``F_k - F0 - T gamma_k`` of each new point against the state before it.
    """

    T: np.ndarray
    F0: np.ndarray
    P: np.ndarray
    sse: np.ndarray
    weight: float
    residuals: np.ndarray


def rls_continue(T: np.ndarray, F0: np.ndarray, P: np.ndarray, gamma: np.ndarray,
                 F: np.ndarray, *, forgetting: float = 1.0, form: str = "textbook",
                 sse: np.ndarray | None = None, weight: float = 0.0) -> RlsContinued:
    """Continue Eq. (2) from a prior ``(T, F0, P)`` with new points in time order.

    Parameters
    ----------
    T : ndarray, shape (m, n)
        Prior T, load units per deg.
    F0 : ndarray, shape (m,)
        Prior intercept.
    P : ndarray, shape (n+1, n+1)
        Prior covariance scale of ``[F0, T]`` (intercept first); the batch fit's
        ``(X^T X)^-1``.
    gamma : ndarray, shape (N, n)
        New control vectors, deg, in recording-time order.
    F : ndarray, shape (N, m)
        Loads measured at them.
    forgetting : float
        alpha, 0 < alpha <= 1: each older point weighs alpha times the next.
    form : {"textbook", "printed"}
    sse : ndarray, shape (m,), optional
        Prior residual sum of squares (zeros by default).
    weight : float
        Prior effective number of points.

    Returns
    -------
    RlsContinued

    Raises
    ------
    InputError
        Shapes disagree, alpha outside (0, 1], an unknown form or a P that is not a
        finite symmetric matrix.
    """
    T = np.array(T, dtype=float)
    F0 = np.array(F0, dtype=float)
    P = np.array(P, dtype=float)
    gamma = np.atleast_2d(np.asarray(gamma, dtype=float))
    F = np.atleast_2d(np.asarray(F, dtype=float))
    m, n = T.shape
    if F0.shape != (m,) or P.shape != (n + 1, n + 1) or gamma.shape[1:] != (n,) \
            or F.shape != (gamma.shape[0], m):
        raise InputError(f"prior T {T.shape}, F0 {F0.shape}, P {P.shape} and points gamma "
                         f"{gamma.shape}, F {F.shape} do not fit together")
    if not np.all(np.isfinite(P)) or not np.allclose(P, P.T, rtol=1e-8, atol=0.0):
        raise InputError("prior covariance P must be a finite symmetric matrix")
    if not 0.0 < forgetting <= 1.0:
        raise InputError(f"forgetting factor must be in (0, 1], got {forgetting}")
    if form not in _FORMS:
        raise InputError(f"RLS form must be one of {', '.join(_FORMS)}, got {form!r}")
    theta = np.hstack([F0[:, None], T])
    S = np.zeros(m) if sse is None else np.array(sse, dtype=float)
    w = float(weight)
    X = np.hstack([np.ones((gamma.shape[0], 1)), gamma])
    residuals = np.empty_like(F)
    # sequential by nature: one update per recording (a handful), not per sample
    for k in range(X.shape[0]):
        x = X[k]
        e = F[k] - theta @ x
        residuals[k] = e
        S = forgetting * (S + e ** 2 / (forgetting + x @ P @ x))
        w = forgetting * w + 1.0
        theta, P = rls_step(theta, P, x, F[k], forgetting, form)
    return RlsContinued(T=theta[:, 1:], F0=theta[:, 0], P=P, sse=S, weight=w,
                        residuals=residuals)


@dataclass
class IncrementUpdate:
    """One loop update of T on an increment (Eq. (2)), with change detection.

    Attributes
    ----------
    T : ndarray (m, n)
    P : ndarray (n, n)
    chi2 : float
        Normalised innovation ``sum_i e_i^2 / (sigma_i^2 (alpha + dg^T P dg))`` with ``e``
        the a-priori error of the increment; about m when T describes the rotor.
    inflation : float
        The factor P was multiplied by before the update (1: none).
    residual : ndarray (m,)
        The a-priori error ``dF - T dg``.
    """

    T: np.ndarray
    P: np.ndarray
    chi2: float
    inflation: float
    residual: np.ndarray


def rls_increment(T: np.ndarray, P: np.ndarray, dgamma: np.ndarray, dF: np.ndarray,
                  noise_var: np.ndarray, *, forgetting: float = 1.0, form: str = "textbook",
                  detect: float = 4.0, max_inflation: float = 1.0e3,
                  trace_max: float | None = None) -> IncrementUpdate:
    """Eq. (2) on one increment, with P inflated when the increment contradicts T.

    The a-priori error of an increment has, if T is right, the variance
    ``sigma_i^2 (alpha + dg^T P dg)`` per row (``P`` the covariance scale of T's rows,
    ``sigma_i^2`` the recording-to-recording variance; an increment differences two
    recordings, which the alpha term stands for). When the normalised innovation per row
    ``chi2 / m`` exceeds ``detect``, the rotor no longer behaves as the points behind P
    did (a drift, a different operating point, a T from another day): P is multiplied by
    ``chi2 / m`` (at most ``max_inflation``) before the update, the covariance reset
    that lets the new point outweigh the prior in its direction instead of a few per
    cent of it (a step of a quarter of the identification's range carries ~1/50 of its
    information).

    Parameters
    ----------
    T : ndarray (m, n)
    P : ndarray (n, n)
        Covariance scale of T's rows (deg^-2).
    dgamma : ndarray (n,)
    dF : ndarray (m,)
    noise_var : ndarray (m,)
        Per-row noise variance of one recording's coefficients.
    forgetting, form
        As in :func:`rls_step`.
    detect : float
        Threshold on ``chi2 / m``; ``inf`` disables the reset.
    max_inflation : float
    trace_max : float, optional
        Bound on ``trace(P)`` (deg^-2): the reset inflates P at most up to it, and P after
        the update is scaled down to it. Forgetting with steps that carry no information
        (near-zero increments) otherwise grows P by ``1/alpha`` per step without end
        (x1.25 at alpha 0.8: over 40 steps the rank rule lost every direction of T).

    Returns
    -------
    IncrementUpdate
    """
    T = np.asarray(T, dtype=float)
    P = np.asarray(P, dtype=float)
    dg = np.asarray(dgamma, dtype=float)
    dF = np.asarray(dF, dtype=float)
    var = np.maximum(np.asarray(noise_var, dtype=float), 1e-300)
    m = T.shape[0]
    e = dF - T @ dg
    chi2 = float(np.sum(e ** 2 / var) / (forgetting + dg @ P @ dg))
    inflation = 1.0
    if chi2 / m > detect:
        inflation = float(min(chi2 / m, max_inflation))
        if trace_max is not None:
            inflation = max(1.0, min(inflation, float(trace_max) / max(np.trace(P), 1e-300)))
        P = P * inflation
    T2, P2 = rls_step(T, P, dg, dF, forgetting, form)
    if trace_max is not None and np.trace(P2) > trace_max:
        P2 = P2 * (float(trace_max) / float(np.trace(P2)))
    return IncrementUpdate(T=T2, P=P2, chi2=chi2, inflation=inflation, residual=e)
