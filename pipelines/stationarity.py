"""Is a recording steady? Drift tests and settling transients of per-revolution coefficients.

The per-revolution n/rev coefficients of a hall recording are not independent from one
revolution to the next: the recirculating wake moves every harmonic over several
revolutions (first-order Gauss-Markov in the plant, ``hhcctl.hil.disturbances``). A drift
test that assumes independent revolutions therefore calls stationary wander "drift", and
testing dozens of (signal, harmonic) pairs each at 5 % calls almost every recording
unsteady. This module owns the statistics that replace it (docs/analysis.md):

- :func:`autocorrelation_time`: the integrated autocorrelation time of a series from its
  sample autocorrelation (Geyer's initial positive sequence, pooled over the cosine and
  sine series of one harmonic), so the effective sample size is R / tau_int;
- :func:`drift_test`: least-squares trend of each coefficient pair, its variance inflated
  by tau_int, an F(2, 2 (ESS - 2)) p-value; pairs with fewer than
  ``MIN_ESS`` effective revolutions cannot be judged;
- :func:`holm`: Holm's step-down procedure over the tested pairs, so the stated rate is a
  family-wise rate per recording;
- :func:`settling_length`: leading revolutions of a decaying transient (MSER truncation,
  White 1997, over every coefficient series at once, confirmed by a head-versus-tail test
  so that a stationary recording keeps all its revolutions).

No library offers these for multivariate, short (tens of samples) series with a
family-wise rate: statsmodels' HAC estimators need far longer series to hold their size,
and it is not a dependency. Everything is vectorised over (harmonic, signal) with numpy;
the F tail comes from ``scipy.special.fdtrc``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["DriftTest", "Settling", "autocorrelation_time", "drift_test", "holm",
           "settling_length", "defaults"]


class defaults:  # noqa: N801 - a namespace of this module's defaults
    """Stationarity defaults (documented in docs/analysis.md)."""

    #: Family-wise false-alarm rate of the steady verdict per recording.
    ALPHA = 0.05
    #: A fitted drift below this fraction of the pair's amplitude does not matter for
    #: control and is accepted however significant (slow speed wander of a large
    #: harmonic); well below the 2 % the verdict must detect.
    MATERIAL_DRIFT = 0.01
    #: Fewer effective revolutions than this: drift cannot be judged (not steady).
    MIN_ESS = 6.0
    #: Largest lag of the autocorrelation sum, as a fraction of the revolutions.
    MAX_LAG_FRACTION = 0.25
    #: Settling: the transient may take at most this fraction of the revolutions.
    SETTLE_MAX_FRACTION = 0.5
    #: Settling: family-wise rate of the head-versus-tail confirmation.
    SETTLE_ALPHA = 0.01
    #: Settling: revolutions kept at least after the transient.
    SETTLE_MIN_TAIL = 16


@dataclass(frozen=True)
class DriftTest:
    """Trend test of every coefficient pair, arrays of shape (K, N).

    Attributes
    ----------
    drift : ndarray
        Magnitude of the fitted change of the (c, s) vector over the window, signal units.
    z : ndarray
        The same in standard errors (sqrt of the chi-square form of the statistic).
    p : ndarray
        p-value of "no trend" (F distribution), NaN where not judged.
    ess : ndarray
        Effective sample size R / tau_int, revolutions.
    judged : ndarray of bool
        ESS >= MIN_ESS and enough revolutions.
    """

    drift: np.ndarray
    z: np.ndarray
    p: np.ndarray
    ess: np.ndarray
    judged: np.ndarray


@dataclass(frozen=True)
class Settling:
    """Leading transient found by :func:`settling_length`.

    Attributes
    ----------
    count : int
        Revolutions left out at the start (0 when none).
    settled : bool
        False when the transient lasts beyond ``SETTLE_MAX_FRACTION`` of the recording.
    z : float
        Largest head-versus-tail difference, standard errors (0 when not tested).
    """

    count: int
    settled: bool
    z: float


#: Small-sample bias of a detrended sample autocorrelation per lag, in (1 + tau)/R units.
#: 4 (rather than the textbook 1-2 for one lag) because the Geyer sum selects its lags
#: where the estimate is high; calibrated on the plant's recirculation (docs/analysis.md).
_BIAS = 4.0
#: Denominator degrees of freedom per effective revolution of the F reference: one
#: series' worth (ESS - 2) even for a (c, s) pair, whose two residual variances share
#: the same wander and are not independent estimates.
_DF = 1.0


def _detrend(x: np.ndarray) -> np.ndarray:
    """Residuals of a least-squares line through axis 0."""
    R = x.shape[0]
    t = np.arange(R, dtype=float) - (R - 1) / 2.0
    xm = x - x.mean(axis=0)
    b = np.tensordot(t, xm, axes=(0, 0)) / max((t * t).sum(), 1e-300)
    xm -= t.reshape((R,) + (1,) * (x.ndim - 1)) * b
    return xm


#: Bytes of complex spectrum per block of series in the FFT autocorrelation (bounds memory
#: for long recordings: the series are transformed a block of columns at a time).
_ACF_BLOCK_BYTES = 16 * 1024 * 1024


def _fast_len(n: int) -> int:
    """The smallest 2^a 3^b 5^c >= n (lengths pocketfft transforms fastest)."""
    best = 1 << max(0, (int(n) - 1).bit_length())
    p5 = 1
    while p5 < best:
        p35 = p5
        while p35 < best:
            m = p35
            while m < n:
                m *= 2
            best = min(best, m)
            p35 *= 3
        p5 *= 5
    return best


def _lagged_products(e: np.ndarray, L: int) -> np.ndarray:
    """sum_t e[t + k] e[t] for k = 1..L along axis 0, shape (L,) + e.shape[1:].

    By FFT (zero-padded to at least R + L, so the circular products are the linear ones),
    a block of columns at a time: O(R log R) per series instead of O(R L), with memory
    bounded by ``_ACF_BLOCK_BYTES`` whatever the length.
    """
    R = e.shape[0]
    flat = e.reshape(R, -1)
    nfft = _fast_len(R + L)
    out = np.empty((L, flat.shape[1]))
    step = max(1, _ACF_BLOCK_BYTES // (16 * (nfft // 2 + 1)))
    for a in range(0, flat.shape[1], step):
        F = np.fft.rfft(flat[:, a:a + step], n=nfft, axis=0)
        out[:, a:a + step] = np.fft.irfft(F.real * F.real + F.imag * F.imag, n=nfft,
                                          axis=0)[1:L + 1]
    return out.reshape((L,) + e.shape[1:])


def _acf_lags(R: int, max_lag: int | None) -> int:
    L = max_lag if max_lag is not None else max(2, int(defaults.MAX_LAG_FRACTION * R))
    return min(L, R - 2)


def _acf(residuals, max_lag: int | None) -> np.ndarray:
    """Sample autocorrelation at lags 1..L, pooled over the series given, shape (L, ...)."""
    R = residuals[0].shape[0]
    L = _acf_lags(R, max_lag)
    den = sum((e * e).sum(axis=0) for e in residuals)
    if L < 1:
        return np.zeros((0,) + np.shape(den))
    rho = sum(_lagged_products(e, L) for e in residuals)
    return rho / np.maximum(den, np.finfo(float).tiny)


def _tau_from_acf(rho: np.ndarray, R: int) -> np.ndarray:
    """Geyer's initial positive sequence sum of an autocorrelation (L, ...), bias added."""
    full = np.concatenate([np.ones((1,) + rho.shape[1:]), rho])
    npairs = full.shape[0] // 2
    if npairs == 0:
        return np.ones(rho.shape[1:])
    pairs = full[:2 * npairs].reshape((npairs, 2) + full.shape[1:]).sum(axis=1)
    positive = np.cumprod(pairs > 0, axis=0).astype(bool)
    gamma = np.where(positive, pairs, 0.0).sum(axis=0)
    tau = np.maximum(2.0 * gamma - 1.0, 1.0)
    # Small-sample bias of each summed lag (detrended series), applied over the lags used.
    used_lags = 2 * positive.sum(axis=0) - 1
    tau = tau + _BIAS * np.maximum(used_lags, 0) * (1.0 + tau) / R
    return np.clip(tau, 1.0, float(R))


def autocorrelation_time(*residuals: np.ndarray, max_lag: int | None = None,
                         pool: bool = False, pool_axes: int = 0) -> np.ndarray:
    """Integrated autocorrelation time tau_int = 1 + 2 sum_k rho_k, in revolutions.

    The autocorrelation is pooled over the given residual series (cosine and sine of one
    harmonic share the wander's correlation); the sum runs over Geyer's initial positive
    sequence (pairs rho_2m + rho_2m+1 while positive), which stops before the noisy tail.
    Each sample autocorrelation of a detrended series is biased low by about (1 + tau)/R;
    that is added back so short recordings do not overstate their effective size.

    Parameters
    ----------
    *residuals : ndarray, shape (R, ...)
        Zero-mean (detrended) series along axis 0, all of one shape.
    max_lag : int, optional
        Largest lag (default ``MAX_LAG_FRACTION * R``).
    pool : bool
        Average the autocorrelation over all trailing axes too: one tau for the family.
    pool_axes : int
        Average it over this many leading trailing axes only (axes 1..pool_axes).

    Returns
    -------
    ndarray, shape (...) (a 0-d array with ``pool``)
        tau_int >= 1.
    """
    R = residuals[0].shape[0]
    rho = _acf(residuals, max_lag)
    if pool:
        rho = rho.reshape(rho.shape[0], -1).mean(axis=1)
    elif pool_axes:
        rho = rho.mean(axis=tuple(range(1, 1 + pool_axes)))
    return _tau_from_acf(rho, R)


def drift_test(c: np.ndarray, s: np.ndarray, orders) -> DriftTest:
    """Trend test of each (signal, n) coefficient pair against correlated noise.

    For each pair the least-squares slopes b_c, b_s over the R revolutions are compared
    with their standard errors, computed from the detrended residual variance and
    inflated by the integrated autocorrelation time: var(b) = tau_int sigma^2 / sum(t^2).
    The statistic f = (b_c^2/var_c + b_s^2/var_s) / 2 is referred to F(2, 2 (ESS - 2))
    (for n = 0, f = b_c^2/var_c and F(1, ESS - 2)).

    Parameters
    ----------
    c, s : ndarray, shape (R, K, N)
        Per-revolution coefficients.
    orders : sequence of int
        The K orders n.

    Returns
    -------
    DriftTest
    """
    from scipy.special import fdtrc

    R = c.shape[0]
    shape = c.shape[1:]
    if R < 4:
        nan = np.full(shape, np.nan)
        return DriftTest(nan, nan.copy(), nan.copy(), np.full(shape, float(R)),
                         np.zeros(shape, bool))
    zero = (np.asarray(orders) == 0)[:, None] & np.ones(shape, bool)
    ec, es = _detrend(c), _detrend(s)
    # The lagged products of each series once; the pair's, the n = 0 series' and the
    # family's pooled autocorrelations are all ratios of their sums.
    L = _acf_lags(R, None)
    tiny = np.finfo(float).tiny
    dc, ds = (ec * ec).sum(axis=0), (es * es).sum(axis=0)
    pc, ps = _lagged_products(ec, L), _lagged_products(es, L)
    own = np.where(zero, _tau_from_acf(pc / np.maximum(dc, tiny), R),
                   _tau_from_acf((pc + ps) / np.maximum(dc + ds, tiny), R))
    # The family's pooled autocorrelation is far steadier than one pair's: a pair whose
    # own estimate falls below it by chance would claim an effective size it does not
    # have, which is what inflates the extreme tail Holm's procedure lives in.
    live = dc > 0
    if live.any():
        both = live & ~zero
        rho = (pc * live + ps * both) / np.maximum(dc * live + ds * both, tiny)
        pooled = float(_tau_from_acf(rho.reshape(L, -1).mean(axis=1), R))
    else:
        pooled = 1.0
    tau = np.maximum(own, pooled)
    ess = R / tau
    t = np.arange(R, dtype=float) - (R - 1) / 2.0
    sxx = float((t * t).sum())
    bc = np.tensordot(t, c - c.mean(axis=0), axes=(0, 0)) / sxx
    bs = np.tensordot(t, s - s.mean(axis=0), axes=(0, 0)) / sxx
    vc = (ec * ec).sum(axis=0) / (R - 2) * tau / sxx
    vs = (es * es).sum(axis=0) / (R - 2) * tau / sxx
    drift = (R - 1) * np.hypot(bc, bs)
    scale = np.abs(c).mean(axis=0) + np.abs(s).mean(axis=0)
    # A noise-free (or quantisation-only) series: a slope within rounding is no drift.
    flat = drift <= 1e-9 * (1.0 + scale)
    chi = np.where(zero, bc * bc / np.maximum(vc, tiny),
                   bc * bc / np.maximum(vc, tiny) + bs * bs / np.maximum(vs, tiny))
    chi = np.where(flat, 0.0, chi)
    dfn = np.where(zero, 1.0, 2.0)
    dfd = np.maximum(np.where(zero, 1.0, _DF) * (ess - 2.0), 1.0)
    p = fdtrc(dfn, dfd, chi / dfn)
    judged = np.full(shape, R / pooled >= defaults.MIN_ESS) | flat
    return DriftTest(drift=drift, z=np.sqrt(chi), p=p, ess=ess, judged=judged)


def holm(p: np.ndarray, alpha: float) -> np.ndarray:
    """Holm's step-down rejections at family-wise rate ``alpha`` (NaN p: not in the family).

    Returns
    -------
    ndarray of bool, shape of ``p``
        True where "no drift" is rejected.
    """
    flat = np.asarray(p, float).ravel()
    ok = np.isfinite(flat)
    reject = np.zeros(flat.size, bool)
    m = int(ok.sum())
    if m:
        idx = np.flatnonzero(ok)[np.argsort(flat[ok], kind="stable")]
        thresholds = alpha / (m - np.arange(m))
        passed = flat[idx] <= thresholds
        # step-down: reject in order until the first p above its threshold
        n_rej = m if passed.all() else int(np.argmin(passed))
        reject[idx[:n_rej]] = True
    return reject.reshape(np.shape(p))


def settling_length(c: np.ndarray, s: np.ndarray, orders) -> Settling:
    """Leading revolutions that belong to a decaying transient.

    MSER truncation over every coefficient series at once: the truncation d (0 up to
    ``SETTLE_MAX_FRACTION`` of R) minimises sum_j SSE_j(d) / (sigma_j^2 (R - d)^2), the
    squared standard error of the remaining mean, each series scaled by its noise in the
    second half (so channels of different units weigh alike). A stationary recording's
    curve grows like 1/(R - d) and its minimum falls at small d by chance, so the cut is
    kept only when the series start off their level (a fixed head against the rest,
    Bonferroni at ``SETTLE_ALPHA``, standard errors inflated by the autocorrelation
    time) and only over the series that do. MSER stops early on a long exponential (the
    bias left is below the remaining mean's standard error, not below the scatter), so
    the same test is repeated on what is left until it passes; a cut that reaches
    ``SETTLE_MAX_FRACTION`` of R means the recording does not settle.

    Parameters
    ----------
    c, s : ndarray, shape (R, K, N)
    orders : sequence of int

    Returns
    -------
    Settling
    """
    from scipy.special import ndtri

    R = c.shape[0]
    d_max = int(defaults.SETTLE_MAX_FRACTION * R)
    d_max = min(d_max, R - defaults.SETTLE_MIN_TAIL)
    if d_max < 1:
        return Settling(0, True, 0.0)
    nonzero = np.asarray(orders) != 0
    x = np.concatenate([c.reshape(R, -1), s[:, nonzero].reshape(R, -1)], axis=1)
    half = x[R // 2:]
    sig2 = half.var(axis=0, ddof=1)
    live = sig2 > 1e-18 * (1.0 + np.einsum("rj,rj->j", half, half) / half.shape[0])
    if not live.any():
        return Settling(0, True, 0.0)
    if not live.all():
        x = x[:, live]
    x /= np.sqrt(sig2[live])   # in place: one copy of the series, however long
    total, zmax = 0, 0.0
    while True:
        d, z = _settling_pass(x[total:], d_max - total, ndtri)
        if d == 0:
            return Settling(total, True, zmax if total else z)
        total += d
        zmax = max(zmax, z)
        if total >= d_max:
            return Settling(total, False, zmax)


def _settling_pass(x: np.ndarray, d_max: int, ndtri) -> tuple[int, float]:
    """One screening + MSER pass over normalised series x (R, J): (cut, largest z)."""
    R = x.shape[0]
    if d_max < 1:
        return 0, 0.0
    # 1. Which series start off their level at all: the mean of a fixed head (R/8, at
    #    least 4 revolutions; fixed, so the test is not tuned to the data) against the
    #    rest, standard errors from the rest's correlation but never below the family's
    #    pooled one (slow wander is what a false cut mistakes for a transient);
    #    Bonferroni over the series at SETTLE_ALPHA.
    h = max(4, R // 8)
    head, rest = x[:h], x[h:]
    er = _detrend(rest)
    # each series' and the family's pooled tau from one set of lagged products
    rho = _acf((er,), None)
    del er
    tau = np.maximum(_tau_from_acf(rho, rest.shape[0]),
                     _tau_from_acf(rho.reshape(rho.shape[0], -1).mean(axis=1), rest.shape[0]))
    se = np.sqrt(rest.var(axis=0, ddof=1) * tau * (1.0 / h + 1.0 / rest.shape[0]))
    z = np.abs(head.mean(axis=0) - rest.mean(axis=0)) / np.maximum(se, 1e-300)
    crit = float(ndtri(1.0 - defaults.SETTLE_ALPHA / (2.0 * x.shape[1])))
    moved = z > crit
    if not moved.any():
        return 0, float(z.max())
    # 2. Where they settle: MSER over the series that moved (the others would only add
    #    their 1/(R - d) growth and outvote the transient). Suffix sums give the SSE of
    #    x[d:] for every d at once.
    xm = x[:, moved]
    s1 = np.cumsum(xm[::-1], axis=0)[::-1]
    s2 = np.cumsum((xm * xm)[::-1], axis=0)[::-1]
    n = (R - np.arange(R))[:, None].astype(float)
    mser = ((s2 - s1 * s1 / n) / (n * n)).sum(axis=1)[:d_max + 1]
    return int(np.argmin(mser)), float(z[moved].max())
