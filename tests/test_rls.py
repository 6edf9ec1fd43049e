"""RLS (Eq. (2)) and batch least squares: known answers and cross-checks."""

import numpy as np
import pytest

from hhcctl.errors import InputError
from hhcctl.pipelines.batch_ls import batch_identify
from hhcctl.pipelines.rls import rls_identify


def _plant(seed=0, m=8, n=4, N=14, noise=0.0):
    rng = np.random.default_rng(seed)
    T = rng.normal(size=(m, n)) * 300.0
    F0 = rng.normal(size=m) * 100.0
    gamma = rng.uniform(-0.3, 0.3, size=(N, n))
    F = F0 + gamma @ T.T + noise * rng.normal(size=(N, m))
    return T, F0, gamma, F


def test_batch_exact_on_noise_free_data():
    T, F0, gamma, F = _plant()
    res = batch_identify(gamma, F)
    np.testing.assert_allclose(res.T, T, rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(res.F0, F0, rtol=1e-10, atol=1e-8)
    assert np.all(res.std_error < 1e-6)


@pytest.mark.parametrize("form", ["textbook", "printed"])
def test_rls_and_batch_agree_on_noise_free_data(form):
    T, F0, gamma, F = _plant(seed=1)
    rls = rls_identify(gamma, F, forgetting=1.0, p0=1e10, form=form)
    batch = batch_identify(gamma, F)
    # a large P0 leaves a prior bias of order 1/P0
    np.testing.assert_allclose(rls.T, batch.T, rtol=1e-6, atol=1e-5)


def test_forms_coincide_at_alpha_one():
    _, _, gamma, F = _plant(seed=2)
    a = rls_identify(gamma, F, forgetting=1.0, form="textbook")
    b = rls_identify(gamma, F, forgetting=1.0, form="printed")
    np.testing.assert_allclose(a.P, b.P, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(a.T, b.T, rtol=1e-12)


def test_textbook_is_exponentially_weighted_least_squares_printed_is_not():
    """For alpha < 1 only the textbook P is the inverse of the weighted information."""
    _, _, gamma, F = _plant(seed=3, N=12)
    alpha, p0 = 0.9, 10.0
    dG = np.diff(gamma, axis=0)
    N = dG.shape[0]
    w = alpha ** (N - 1 - np.arange(N))
    info = alpha ** N / p0 * np.eye(gamma.shape[1]) + (dG.T * w) @ dG
    text = rls_identify(gamma, F, forgetting=alpha, p0=p0, form="textbook")
    printed = rls_identify(gamma, F, forgetting=alpha, p0=p0, form="printed")
    np.testing.assert_allclose(text.P, np.linalg.inv(info), rtol=1e-9)
    # the printed update divides only P, not the gain term, by alpha: its P is larger
    # by a growing margin and is no longer that inverse
    rel = np.linalg.norm(printed.P - text.P) / np.linalg.norm(text.P)
    assert rel > 0.05
    assert np.all(np.linalg.eigvalsh(printed.P - text.P) > -1e-12)


def test_rls_tracks_a_change_with_forgetting():
    rng = np.random.default_rng(4)
    T1, T2 = rng.normal(size=(2, 8, 4)) * 100
    gamma = rng.uniform(-0.3, 0.3, size=(60, 4))
    F = np.vstack([gamma[:30] @ T1.T, gamma[30:] @ T2.T])
    slow = rls_identify(gamma, F, forgetting=1.0, p0=1e6)
    fast = rls_identify(gamma, F, forgetting=0.7, p0=1e6)
    assert np.abs(fast.T - T2).max() < 0.05 * np.abs(slow.T - T2).max()


def test_weighted_batch_equals_scaled_lstsq():
    T, F0, gamma, F = _plant(seed=5, N=20, noise=1.0)
    rng = np.random.default_rng(6)
    var = rng.uniform(0.5, 4.0, size=F.shape)
    res = batch_identify(gamma, F, var, weighted=True)
    X = np.hstack([np.ones((len(gamma), 1)), gamma])
    for i in range(F.shape[1]):
        sw = 1 / np.sqrt(var[:, i])
        beta = np.linalg.lstsq(X * sw[:, None], F[:, i] * sw, rcond=None)[0]
        np.testing.assert_allclose(res.T[i], beta[1:], rtol=1e-9)
        np.testing.assert_allclose(res.F0[i], beta[0], rtol=1e-9)


def test_leave_one_out_equals_refit():
    T, F0, gamma, F = _plant(seed=7, N=15, noise=3.0)
    res = batch_identify(gamma, F)
    j = 4
    keep = np.arange(len(gamma)) != j
    sub = batch_identify(gamma[keep], F[keep])
    pred = sub.F0 + sub.T @ gamma[j]
    np.testing.assert_allclose(res.loo_residuals[j], F[j] - pred, rtol=1e-8, atol=1e-8)


def test_standard_errors_match_scatter():
    """Over many noisy repetitions the reported se matches the spread of the estimates."""
    T, F0, gamma, _ = _plant(seed=8, N=25)
    rng = np.random.default_rng(9)
    est, se = [], []
    for _ in range(300):
        F = F0 + gamma @ T.T + 2.0 * rng.normal(size=(25, 8))
        r = batch_identify(gamma, F)
        est.append(r.T)
        se.append(r.std_error)
    ratio = np.std(est, axis=0) / np.mean(se, axis=0)
    assert 0.85 < ratio.mean() < 1.15


@pytest.mark.parametrize("kw", [{"forgetting": 0.0}, {"forgetting": 1.2}, {"p0": -1.0},
                                {"form": "other"}])
def test_rls_rejects_bad_parameters(kw):
    _, _, gamma, F = _plant()
    with pytest.raises(InputError):
        rls_identify(gamma, F, **kw)


def test_weighted_needs_variances():
    _, _, gamma, F = _plant()
    with pytest.raises(InputError):
        batch_identify(gamma, F, weighted=True)
