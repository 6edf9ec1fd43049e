"""Issue 3, test 7: each disturbance off gives a clean signal; on, its size matches its setting."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hhcctl.hil import disturbances as dist
from hhcctl.hil.plant import STATUS_OVERRANGE, STATUS_SPEED, RotorPlant

from plant_helpers import clean_signal, dft, physical, variant

S = 256     # samples per revolution of the test variants: keeps these tests fast


def test_all_off_is_clean_to_half_a_count():
    p = RotorPlant(variant("paper-hover-tracking", S))
    x = physical(p, p.run(8).counts)
    err = np.abs(x - clean_signal(p)[None])
    assert np.all(err <= 0.5 * p.scale + 1e-9)
    assert not p.run(4).status.any()


def test_noise_std_matches_setting():
    std = {"Z1": 1.5, "X1": 0.8, "P1": 0.004}
    p = RotorPlant(variant("ideal-hover", S, noise=dist.Noise(std=std)))
    res = physical(p, p.run(64).counts) - clean_signal(p)[None]
    for i, name in enumerate(p.channel_names):
        got = res[..., i].std()
        want = std.get(name, 0.0)
        if want:
            assert got == pytest.approx(want, rel=0.03), name
        else:
            assert got < 0.3 * p.scale[i], name


def test_pickup_amplitude_matches_setting():
    amp = {"Z2": 3.0, "Y1": 1.0}
    p = RotorPlant(variant("ideal-hover", S, pickup=dist.Pickup(50.0, amp)))
    r = p.run(32)
    res = physical(p, r.counts) - clean_signal(p)[None]
    t = (r.t_pulse_ns[:, None] + r.period_ns[:, None] * np.arange(S)[None] / S).ravel() * 1e-9
    basis = np.stack([np.cos(2 * np.pi * 50 * t), np.sin(2 * np.pi * 50 * t)], axis=1)
    for i, name in enumerate(p.channel_names):
        coef = np.linalg.lstsq(basis, res[..., i].ravel(), rcond=None)[0]
        assert math.hypot(*coef) == pytest.approx(amp.get(name, 0.0), abs=0.02 * max(amp.values())), name


def test_recirculation_size_grows_with_thrust_and_order_as_set():
    rc = dist.Recirculation(force_N=3.0, moment_Nm=1.0, thrust_ref_N=1500.0, thrust_exponent=1.5,
                            order_exponent=0.5, tau_revs=2.0, max_harmonic=8)
    p = RotorPlant(variant("ideal-hover", S, recirculation=rc))
    x = physical(p, p.run(400).counts)
    clean = clean_signal(p)
    cal = np.array(p.header()["balance"]["calibration"])
    n_tr = cal.shape[1]
    hub = (x[..., :n_tr] - clean[None, :, :n_tr]) @ cal.T           # (R, S, 6)
    std = rc.std(1500.0, 8)
    phi = math.exp(-1.0 / rc.tau_revs)
    # A revolution's coefficient averages the wander across it: std * sqrt((1 + phi) / 2).
    z = []
    for n in range(1, 9):
        c, s = dft(hub, n)
        z.append(c[:, :5] / std[:5, 2 * n - 1])
        z.append(s[:, :5] / std[:5, 2 * n])
    z = np.concatenate(z, axis=1)
    assert z.std() == pytest.approx(math.sqrt((1 + phi) / 2), rel=0.07)
    # Off: nothing. Thrust scaling: (2500/1500)^1.5 at 2500 N.
    assert rc.std(2500.0, 8)[2, 7] == pytest.approx(std[2, 7] * (2500 / 1500) ** 1.5)
    assert not dist.Recirculation().std(1500.0, 8).any()


def test_quantisation_step_matches_adc_bits():
    noise = dist.Noise({"Z1": 1.0})
    p = RotorPlant(variant("ideal-hover", S, quantisation=dist.Quantisation(10), noise=noise))
    fine = RotorPlant(variant("ideal-hover", S, noise=noise))
    counts = p.run(32).counts
    assert np.all(counts % 64 == 0)
    assert np.any(fine.run(1).counts % 64 != 0)
    fine = RotorPlant(variant("ideal-hover", S, noise=noise))
    assert np.array_equal(fine.scale, p.scale)
    # Same noise draws, so the difference is the coarse ADC's error: uniform over a step.
    err = (counts[..., 0].astype(float) - fine.run(32).counts[..., 0]) * p.scale[0]
    step = 64 * p.scale[0]
    assert np.abs(err).max() <= 0.5 * step + p.scale[0]
    assert err.std() == pytest.approx(step / math.sqrt(12), rel=0.05)


def test_speed_jitter_std_and_status_bit():
    p = RotorPlant(variant("ideal-hover", 64, speed_jitter=dist.SpeedJitter(0.004, 1.0)))
    r = p.run(1500)
    rel = 1e9 / 17.5 / r.period_ns - 1.0
    assert rel.std() == pytest.approx(0.004, rel=0.08)
    assert np.array_equal((r.status & STATUS_SPEED) > 0, np.abs(rel) > 0.01 * (1 + 1e-6)) or \
        abs(int(((r.status & STATUS_SPEED) > 0).sum()) - int((np.abs(rel) > 0.01).sum())) <= 1
    still = RotorPlant(variant("ideal-hover", 64)).run(50)
    assert np.all(still.period_ns == round(1e9 / 17.5)) and not still.status.any()


def test_spikes_clip_at_the_set_rate():
    sp = dist.Spikes(rate_per_rev=0.2, amplitude_fs=1.5, width_samples=8, channels=("Z3",))
    p = RotorPlant(variant("ideal-hover", 64, spikes=sp))
    r = p.run(600)
    flagged = (r.status & STATUS_OVERRANGE) > 0
    assert flagged.mean() == pytest.approx(0.2, abs=3 * math.sqrt(0.2 * 0.8 / 600))
    sat = (np.abs(r.counts[..., 2].astype(int)) >= 32767).any(axis=1)
    assert np.array_equal(sat, flagged)
    others = np.delete(r.counts, 2, axis=2)
    assert np.abs(others.astype(int)).max() < 32767


def test_switching_one_disturbance_leaves_the_others_draws_alone():
    noise = dist.Noise({"Z1": 1.0})
    a = RotorPlant(variant("ideal-hover", S, noise=noise)).run(4).counts
    b = RotorPlant(variant("ideal-hover", S, noise=noise,
                           pickup=dist.Pickup(50.0, {"Y1": 2.0}))).run(4).counts
    assert np.array_equal(a[..., 0], b[..., 0])
