"""analyze(): window statistics, exclusion, steady verdict, interference, hub loads."""

import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from hhcctl.errors import InputError
from hhcctl.formats.opening import open_recording
from hhcctl.formats.tedas import write_tdx
from hhcctl.pipelines.analysis import (analyze, clock_position, parse_label, round_se,
                                       round_to_se, se_decimals, steady_verdict)
from hhcctl.pipelines.analysis import defaults as analysis_defaults
from hhcctl.pipelines.harmonics import block_coefficients, dft_matrix

from tdx_bytes import header_dict

S = 512


def make(tmp_path, x, name="r.tdx", scale=0.01, status=None, rev_index=None, **hdr):
    C = x.shape[2]
    names = hdr.pop("names", [f"Z{i + 1}" for i in range(C)])
    h = header_dict(x.shape[1], channels=names, scale=scale, **hdr)
    counts = np.clip(np.round(x / scale), -32768, 32767).astype(np.int16)
    return write_tdx(tmp_path / name, h, counts, status=status, rev_index=rev_index)


def tone(R, f_rev, amp, phase=0.0, S=S):
    t = np.arange(R)[:, None] + np.arange(S)[None, :] / S
    return amp * np.cos(2 * np.pi * f_rev * t + phase)


def test_stats_mean_std_se(tmp_path):
    rng = np.random.default_rng(0)
    R = 64
    psi = 2 * np.pi * np.arange(S) / S
    x = (50 * np.cos(psi) + 20 * np.sin(psi))[None, :, None] + rng.normal(0, 2.0, (R, S, 1))
    res = analyze(make(tmp_path, x), harmonics=[1], interference=False)
    st = res.stats("Z1", 1)
    assert st.c == pytest.approx(50, abs=0.05) and st.s == pytest.approx(20, abs=0.05)
    assert st.amp == pytest.approx(np.hypot(50, 20), abs=0.05)
    # white noise sigma: per-revolution coefficient std = sigma * sqrt(2/S)
    assert st.std_c == pytest.approx(2.0 * np.sqrt(2 / S), rel=0.25)
    assert st.se_c == pytest.approx(st.std_c / 8)
    assert st.count == 64 and res.steady
    np.testing.assert_allclose(res.vector(["Z1.1c", "Z1.1s"]), [st.c, st.s])
    np.testing.assert_allclose(res.variance(["Z1.1s"]), [st.se_s ** 2])
    # picklable result for distributed use
    assert pickle.loads(pickle.dumps(res)).stats("Z1", 1) == st


def test_flagged_and_saturated_revolutions_left_out(tmp_path):
    R = 12
    psi = 2 * np.pi * np.arange(S) / S
    x = np.tile((10 * np.cos(psi))[None, :, None], (R, 1, 2))
    x[3, 10, 1] = 1e6  # clipped to +32767 counts on Z2
    x[3, 10, 0] = 0
    status = np.zeros(R, np.uint16)
    status[7] = 2  # pulse interpolated
    p = make(tmp_path, x, status=status)
    res = analyze(p, harmonics=[1], interference=False)
    assert res.revolutions_used == 10
    assert res.excluded == {"status": 2, "overrange": 0, "gap": 0} or res.excluded["status"] == 2
    # over-range on Z2 only matters when Z2 is analysed: rev 3 carries status bit 0 too
    assert 3 not in res.used_rev_index.tolist() and 7 not in res.used_rev_index.tolist()
    assert res.stats("Z1", 1).c == pytest.approx(10, abs=0.01)


def test_revs_selection_and_errors(tmp_path):
    x = np.zeros((10, S, 1))
    p = make(tmp_path, x)
    assert analyze(p, harmonics=[0], revs=slice(2, 6), interference=False).revolutions_used == 4
    with pytest.raises(InputError, match="no revolutions"):
        analyze(p, harmonics=[0], revs=slice(20, 30))
    with pytest.raises(InputError, match="no signal"):
        analyze(p, signals=["Q9"])
    with pytest.raises(InputError, match="calibration"):
        analyze(p, hub=True)


def test_transient_is_not_steady(tmp_path):
    rng = np.random.default_rng(1)
    R = 48
    psi = 2 * np.pi * np.arange(S) / S
    amp = 100 + 30 * np.exp(-np.arange(R) / 6.0)  # a decaying transient after a control change
    x = amp[:, None, None] * np.cos(psi)[None, :, None] + rng.normal(0, 1.0, (R, S, 1))
    p = make(tmp_path, x)
    res = analyze(p, harmonics=[1], interference=False, settle="none")
    # kept whole, the transient is still found and named
    assert not res.steady and res.settling == 0 and res.transient_kept > 10
    assert res.drift[0, 0] > 10
    assert "settling transient" in res.unsteady()[0]
    # 30 N decaying over 6 revolutions is still 0.5 N (8 noise se) after half the
    # recording: it does not settle within it, and says so
    auto = analyze(p, harmonics=[1], interference=False)
    assert not auto.steady and not auto.settled and auto.settling == 24
    assert auto.unsteady()[0].startswith("does not settle")
    # the settled tail is steady
    assert analyze(p, harmonics=[1], revs=slice(32, None), interference=False).steady


def test_random_walk_drift_detected_but_white_noise_is_steady(tmp_path):
    rng = np.random.default_rng(2)
    R = 64
    psi = 2 * np.pi * np.arange(S) / S
    x = 100 * np.cos(4 * psi)[None, :, None] + rng.normal(0, 20.0, (R, S, 1))
    assert analyze(make(tmp_path, x, "n.tdx", scale=0.05), harmonics=[4], interference=False).steady
    # A random walk of 4/rev (3 N steps) is not stationary: over 64 revolutions most read
    # as drift or as too slow to judge (measured 78 %; a stationary wander: < 5 %).
    flagged = 0
    for seed in range(100):
        r = np.random.default_rng(seed)
        c = (100 + np.cumsum(r.normal(0, 3.0, R)))[:, None, None]
        s = r.normal(0, 0.05, (R, 1, 1))
        ok, _ = steady_verdict(c, s, [4])
        flagged += not ok.all()
    assert flagged >= 65


def test_mains_interference_detected_with_its_harmonic_error(tmp_path):
    rng = np.random.default_rng(4)
    R = 40
    psi = 2 * np.pi * np.arange(S) / S
    x = np.zeros((R, S, 2))
    x[:, :, :] = (20 * np.cos(psi) + 5 * np.sin(3 * psi))[None, :, None]
    x[:, :, 1] += tone(R, 50 / 17.5, 4.0, 0.4)
    x += rng.normal(0, 0.3, x.shape)
    res = analyze(make(tmp_path, x), harmonics=[1, 3, 4])
    assert [t.channel for t in res.interference] == ["Z2"]
    t = res.interference[0]
    assert t.freq_hz == pytest.approx(50.0, abs=0.2)
    assert t.freq_per_rev == pytest.approx(2.857, abs=0.01)
    assert t.amplitude == pytest.approx(4.0, rel=0.03)
    # 2.857/rev puts most of its error into 3/rev, and the per-rev error is what the
    # per-revolution 3/rev coefficients of Z2 scatter by (Z1 has no tone).
    assert t.error_per_rev[3] > t.error_per_rev[1] and t.error_per_rev[3] > t.error_per_rev[4]
    st = res.stats("Z2", 3)
    scatter = np.sqrt(st.std_c ** 2 + st.std_s ** 2)
    assert scatter == pytest.approx(t.error_per_rev[3], rel=0.1)
    # the window-mean error it reports is the actual bias of the mean
    bias = np.hypot(st.c - res.stats("Z1", 3).c, st.s - res.stats("Z1", 3).s)
    assert bias == pytest.approx(t.error_mean[3], abs=0.05)


def test_no_false_interference_on_clean_orders(tmp_path):
    rng = np.random.default_rng(5)
    psi = 2 * np.pi * np.arange(S) / S
    x = (20 * np.cos(psi) + 8 * np.cos(4 * psi + 1))[None, :, None] + rng.normal(0, 0.5, (32, S, 1))
    assert analyze(make(tmp_path, x), harmonics=[1, 4]).interference == []


def test_hub_loads_through_calibration(tmp_path):
    rng = np.random.default_rng(6)
    R = 16
    psi = 2 * np.pi * np.arange(S) / S
    names = ["Z1", "Z2", "X1"]
    amps = np.array([[10, 3], [4, -2], [7, 1]])  # per transducer (1c, 1s)
    x = np.zeros((R, S, 3))
    for i, (a, b) in enumerate(amps):
        x[:, :, i] = 50 * (i + 1) + a * np.cos(psi) + b * np.sin(psi)
    x += rng.normal(0, 0.2, x.shape)
    C = rng.normal(size=(6, 3))
    bal = {"loads": ["Fx", "Fy", "Fz", "Mx", "My", "Mz"], "transducers": names,
           "calibration": C.tolist()}
    p = make(tmp_path, x, names=names, balance=bal)
    res = analyze(p, harmonics=[0, 1], hub=True, signals=["Z1"], interference=False)
    assert res.signals == ["Z1", "Fx", "Fy", "Fz", "Mx", "My"]
    full = analyze(p, harmonics=[0, 1], interference=False)
    tr_c = np.array([full.stats(n, 1).c for n in names])
    tr_0 = np.array([full.stats(n, 0).c for n in names])
    for k, load in enumerate(["Fx", "Fy", "Fz", "Mx", "My"]):
        assert res.stats(load, 1).c == pytest.approx(C[k] @ tr_c, abs=1e-9)
        assert res.stats(load, 0).c == pytest.approx(C[k] @ tr_0, abs=1e-9)
    assert res.units["Fz"] == "N" and res.units["Mx"] == "N*m"


@pytest.mark.parametrize("label, out", [("Z1.1c", ("Z1", 1, "c")), ("Fz.4s", ("Fz", 4, "s")),
                                        ("Fz.0", ("Fz", 0, "c")), ("a.b.2c", ("a.b", 2, "c"))])
def test_parse_label(label, out):
    assert parse_label(label) == out


@pytest.mark.parametrize("label", ["Z1", "Z1.xs", "Z1.0s", "Z1.-1c"])
def test_parse_label_rejects(label):
    with pytest.raises(InputError):
        parse_label(label)


# -- the DFT-matrix analysis against the previous implementation -------------------------
SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "paper-hover-tracking.tdx"
REFERENCE = Path(__file__).parent / "data" / "analysis_reference.json"
#: Issue 22's bound on the change of any coefficient, N (or N*m, deg for P1).
SAME_COEFFICIENTS = 1e-6


def _ulps(x) -> float:
    """A bound of float64 rounding on sums of S products of values of x's size."""
    return float(np.finfo(float).eps * np.abs(x).max() * 2048)


@pytest.mark.parametrize("case", ["default", "hub_0_8"])
def test_coefficients_equal_the_previous_implementation_on_the_sample(case):
    ref = json.loads(REFERENCE.read_text())["cases"][case]
    res = analyze(SAMPLE, **ref["kwargs"])
    assert res.signals == ref["signals"] and res.harmonics == ref["harmonics"]
    for part in ("c", "s"):
        old = np.asarray(ref[part])
        assert np.abs(getattr(res, part) - old).max() <= SAME_COEFFICIENTS
    # the verdict and the known-line tests are the same statistics of the same numbers
    np.testing.assert_array_equal(res.steady_ok, np.asarray(ref["steady_ok"]))
    np.testing.assert_allclose(res.p_value, np.asarray(ref["p_value"]), rtol=1e-9, atol=1e-12)
    assert [t["freq_hz"] for t in res.line_tests] == [t["freq_hz"] for t in ref["line_tests"]]
    for new, old in zip(res.line_tests, ref["line_tests"]):
        for ch, p in old["p_value"].items():
            assert new["p_value"][ch] == pytest.approx(p, rel=1e-9, abs=1e-12)
        for ch, a in old["amplitude"].items():
            assert new["amplitude"][ch] == pytest.approx(a, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("orders", [[0, 1, 2, 3, 4, 5], [1, 4], list(range(0, 200, 3))])
def test_per_revolution_coefficients_are_the_float64_fft_of_the_physical_samples(orders):
    # DFT-matrix product (few orders) or FFT (many): the float64 rfft of counts*scale+offset
    # is the definition (conventions.md); every chunking gives the same numbers.
    rec = open_recording(SAMPLE)
    c_ref, s_ref = block_coefficients(rec.physical(), orders)
    for chunk in (None, 3):
        res = analyze(SAMPLE, harmonics=orders, settle="none", interference=False,
                      chunk_revs=chunk)
        tol = _ulps(rec.physical())
        assert tol < SAME_COEFFICIENTS
        np.testing.assert_allclose(res.c, c_ref, rtol=0, atol=tol)
        np.testing.assert_allclose(res.s, s_ref, rtol=0, atol=tol)


def test_dft_matrix_rows_are_the_conventions_sums():
    S_ = 16
    psi = 2 * np.pi * np.arange(S_) / S_
    W = dft_matrix(S_, [0, 3, 7])
    np.testing.assert_allclose(W[0], np.full(S_, 1 / S_), rtol=1e-15)
    np.testing.assert_allclose(W[1], 2 / S_ * np.cos(3 * psi), atol=1e-16)
    np.testing.assert_allclose(W[5], 2 / S_ * np.sin(7 * psi), atol=1e-16)
    assert not W[3].any()  # sin(0 psi)


def test_interference_search_bounds_memory_by_channel_blocks(tmp_path, monkeypatch):
    # The run is read a block of channels at a time: a block of one channel finds the
    # same tone as one block of all.
    rng = np.random.default_rng(4)
    R = 40
    psi = 2 * np.pi * np.arange(S) / S
    x = np.zeros((R, S, 3))
    x[:, :, :] = (20 * np.cos(psi))[None, :, None]
    x[:, :, 2] += tone(R, 50 / 17.5, 4.0, 0.4)
    x += rng.normal(0, 0.3, x.shape)
    path = make(tmp_path, x)
    whole = analyze(path, harmonics=[1, 3])
    monkeypatch.setattr(analysis_defaults, "INTERFERENCE_BLOCK_BYTES", 1)
    blocked = analyze(path, harmonics=[1, 3])
    assert [t.channel for t in whole.interference] == ["Z3"]
    assert [(t.channel, t.freq_per_rev) for t in blocked.interference] == \
        [(t.channel, t.freq_per_rev) for t in whole.interference]
    assert blocked.interference[0].amplitude == pytest.approx(whole.interference[0].amplitude,
                                                              rel=1e-12)
    # the products are summed in other blocks: equal to rounding of p-values near 1
    for b, w in zip(blocked.line_tests, whole.line_tests):
        assert b["freq_hz"] == w["freq_hz"]
        for ch in w["p_value"]:
            assert b["p_value"][ch] == pytest.approx(w["p_value"][ch], rel=1e-9)
            assert b["amplitude"][ch] == pytest.approx(w["amplitude"][ch], rel=1e-9)


# -- phase, clock position and standard errors (issue 23 item 1) -----------------------
@pytest.mark.parametrize("n,phase", [(1, 0.0), (1, 90.0), (1, 237.5), (2, 359.0), (5, 45.0)])
def test_phase_of_an_analytic_signal(tmp_path, n, phase):
    # x = A cos(n psi - phi): phase phi, whatever n; c = A cos phi, s = A sin phi.
    rng = np.random.default_rng(n)
    psi = 2 * np.pi * np.arange(S) / S
    A = 40.0
    x = A * np.cos(n * psi - np.radians(phase))[None, :, None] + rng.normal(0, 0.5, (32, S, 1))
    res = analyze(make(tmp_path, x), harmonics=[0, n], interference=False)
    st = res.stats("Z1", n)
    assert st.amp == pytest.approx(A, abs=4 * st.se_amp + 0.01)
    diff = (st.phase_deg - phase + 180.0) % 360.0 - 180.0
    assert abs(diff) <= 4 * st.se_phase_deg + 0.02
    assert 0.0 <= st.phase_deg < 360.0
    # the standard error of the phase is that of the amplitude over the amplitude
    assert np.radians(st.se_phase_deg) == pytest.approx(st.se_amp / A, rel=0.5)
    assert np.isnan(res.stats("Z1", 0).phase_deg) and res.stats("Z1", 0).clock == ""


@pytest.mark.parametrize("deg,clock", [(0.0, "12:00"), (90.0, "3:00"), (45.0, "1:30"),
                                       (359.9, "12:00"), (359.0, "11:58"), (-90.0, "9:00"),
                                       (float("nan"), "")])
def test_clock_position(deg, clock):
    assert clock_position(deg) == clock


def test_rounding_to_the_standard_error():
    assert round_se(1.2345) == 1.2 and round_se(0.0012345) == 0.0012 and round_se(123.4) == 120
    assert round_to_se(130.4353, 1.2) == 130.4
    assert round_to_se(130.4353, 12.0) == 130.0
    assert round_to_se(130.4353, 0.0) == 130.4353   # no error known: unchanged
    assert se_decimals(float("nan")) is None


def test_standard_errors_allow_for_the_revolutions_autocorrelation(tmp_path):
    # AR(1) per-revolution coefficients (rho = 0.8): the variance of a mean of R of them
    # is sigma^2 (1 + rho) / (1 - rho) / R, 9x the independent figure std^2 / R.
    rng = np.random.default_rng(11)
    R, S_, rho, sigma = 3000, 16, 0.8, 1.0
    e = rng.normal(0, sigma * np.sqrt(1 - rho ** 2), (R, 2))
    ar = np.zeros((R, 2))
    for r in range(1, R):
        ar[r] = rho * ar[r - 1] + e[r]
    psi = 2 * np.pi * np.arange(S_) / S_
    c = 50 + ar[:, 0]
    s = 20 + ar[:, 1]
    x = (c[:, None] * np.cos(psi) + s[:, None] * np.sin(psi))[:, :, None]
    res = analyze(make(tmp_path, x), harmonics=[1], interference=False,
                  settle="none")
    st = res.stats("Z1", 1)
    truth = sigma * np.sqrt((1 + rho) / (1 - rho) / R)
    assert st.se_c == pytest.approx(sigma / np.sqrt(R), rel=0.1)     # independent figure
    assert st.se_c_eff == pytest.approx(truth, rel=0.25)
    assert st.se_s_eff == pytest.approx(truth, rel=0.25)
    # amplitude and phase by the delta method: along and across the mean vector
    A = np.hypot(50, 20)
    assert st.se_amp == pytest.approx(truth, rel=0.25)
    assert np.radians(st.se_phase_deg) == pytest.approx(truth / A, rel=0.25)
    doc = res.to_json()["harmonics"]["Z1"]["1"]
    assert doc["se_amp"] == round_se(st.se_amp) and doc["clock"] == st.clock
    assert doc["phase_deg"] == round_to_se(st.phase_deg, st.se_phase_deg)
