"""Plant API, dynamics, scenarios, CLI and the end-to-end numbers the demo relies on."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from hhcctl.cli import cli
from hhcctl.errors import InputError
from hhcctl.formats.tedas import read_tdx
from hhcctl.hil.plant import RotorPlant, jacobian
from hhcctl.hil.scenarios import load_scenario, scenario_names
from hhcctl.hil.simulate import simulate
from hhcctl.pipelines.analysis import analyze

from plant_helpers import Z_LABELS, dft, physical, z_amplitudes, z_vector


def test_scenarios_listed_and_unknown_name_names_them():
    names = scenario_names()
    assert {"paper-hover-tracking", "paper-hover-hhc", "hart2-forward-flight"} <= set(names)
    with pytest.raises(InputError, match="paper-hover-tracking"):
        load_scenario("no-such")


def test_paper_hover_tracking_baseline_and_offset_solution():
    p = RotorPlant("paper-hover-tracking")
    h = p.steady_harmonics()
    amps = z_amplitudes(z_vector(h))
    assert np.all((amps >= 128.0) & (amps <= 135.0)), amps
    assert h["Fz.0"] == pytest.approx(1500.0, rel=1e-6)
    t = jacobian("paper-hover-tracking", p.controls, Z_LABELS)
    a = np.vstack([t, 100.0 * np.ones(4)])
    # rcond: T's exact null direction (+,-,+,-) comes out of the elastic model at 1e-11 of
    # the largest singular value (1e-16 in the rigid one), above lstsq's default cutoff.
    x = np.linalg.lstsq(a, np.concatenate([-z_vector(h), [0.0]]), rcond=1e-9)[0]
    assert np.abs(x).max() <= 0.3 and abs(x.sum()) < 1e-6
    c = p.controls
    c["offsets_deg"] = list(x)
    after = z_amplitudes(z_vector(p.steady_harmonics(c)))
    assert after.max() < 0.01 * amps.mean()


def test_identified_t_and_three_steps_reach_the_papers_reduction():
    """Random offsets, least-squares T, three limited zero-sum steps: >= 94.2 %."""
    p = RotorPlant(variant_with_hall())
    rng = np.random.default_rng(3)
    n_avg = 24

    def measure(offsets):
        c = p.controls
        c["offsets_deg"] = list(offsets)
        c["thrust_compensation"] = True
        p.set_controls(c)
        p.settle()
        x = physical(p, p.run(n_avg).counts)
        cc, ss = dft(x[..., :4], 1)
        f = np.empty(8)
        f[0::2], f[1::2] = cc.mean(0), ss.mean(0)
        fz = x[..., :4].sum(axis=2).mean()     # Fz from the Z transducers (1 + g ~ 1)
        return f, fz

    base, fz0 = measure(np.zeros(4))
    g = [np.zeros(4)]
    f = [base]
    for _ in range(10):
        g.append(rng.uniform(-0.3, 0.3, 4))
        f.append(measure(g[-1])[0])
    dg = np.diff(np.array(g), axis=0)
    df = np.diff(np.array(f), axis=0)
    t = np.linalg.lstsq(dg, df, rcond=None)[0].T            # (8, 4)
    gam, fk = np.zeros(4), base
    p.set_controls(p.trim_controls)
    for _ in range(3):
        a = np.vstack([t, 50.0 * np.ones(4)])
        step = np.linalg.lstsq(a, np.concatenate([-fk, [-50.0 * gam.sum()]]), rcond=None)[0]
        gam = np.clip(gam + step, -0.3, 0.3)
        fk, fz = measure(gam)
    red = 1 - z_amplitudes(fk).mean() / z_amplitudes(base).mean()
    assert red >= 0.942, red
    assert abs(fz - fz0) < 0.01 * fz0


def variant_with_hall():
    return load_scenario("paper-hover-tracking")


def test_transient_after_a_control_change_then_settled():
    p = RotorPlant("ideal-hover")
    assert p.settled
    c = p.controls
    c["offsets_deg"] = [0.3, 0.0, -0.3, 0.0]
    p.set_controls(c)
    assert not p.settled
    x = physical(p, p.run(12).counts)
    cc, ss = dft(x[..., :1], 1)
    amp = np.hypot(cc, ss)[:, 0]
    final = z_amplitudes(z_vector(p.steady_harmonics()))[0]
    assert amp[0] < 0.5 * final                  # slew: first revolution far from the end
    assert abs(amp[-1] - final) < 0.01 * final   # settled by the end
    assert np.all(np.diff(amp[:4]) > 0)
    assert p.settled
    # Time and index keep counting.
    r = p.run(2)
    assert r.rev_index.tolist() == [12, 13]
    assert int(r.t_pulse_ns[0]) == 12 * round(1e9 / 17.5)


def test_stop_zeroes_dynamic_inputs_and_keeps_primary():
    p = RotorPlant("paper-hover-hhc")
    c = p.controls
    c["offsets_deg"] = [0.1, 0.2, 0.0, 0.0]
    c["hhc_deg"]["4"] = [0.2, -0.1]
    p.set_controls(c)
    p.stop()
    s = p.controls
    assert s["offsets_deg"] == [0.0] * 4 and all(v == [0.0, 0.0] for v in s["hhc_deg"].values())
    assert s["theta0_deg"] == c["theta0_deg"]


def test_same_seed_same_bits_other_seed_other_bits(tmp_path):
    at = 1778581865000000000  # a fixed start_utc: else each file says when it was made
    a = simulate("paper-hover-hhc", revs=6, path=tmp_path / "a.tdx", start_ns=at)
    b = simulate("paper-hover-hhc", revs=6, path=tmp_path / "b.tdx", start_ns=at)
    c = simulate("paper-hover-hhc", revs=6, seed=5, path=tmp_path / "c.tdx", start_ns=at)
    assert (tmp_path / "a.tdx").read_bytes() == (tmp_path / "b.tdx").read_bytes()
    assert (tmp_path / "a.tdx").read_bytes() != (tmp_path / "c.tdx").read_bytes()
    assert a.seed == b.seed != c.seed


def test_recording_round_trip_through_reader_and_analysis(tmp_path):
    off = [0.1, -0.05, 0.0, 0.02]
    res = simulate("paper-hover-tracking", offsets=off, thrust_compensation=True, revs=32,
                   path=tmp_path / "r.tdx")
    rec = read_tdx(res.path)
    assert rec.n_revolutions == 32 and rec.damage.clean
    assert rec.controls["offsets_deg"] == off and rec.controls["thrust_compensation"] is True
    loads, trans, cal = rec.calibration
    assert list(loads) == ["Fx", "Fy", "Fz", "Mx", "My", "Mz"] and len(trans) == 7
    an = analyze(res.path, harmonics=(0, 1))
    hub = analyze(res.path, harmonics=(0, 1), hub=True)
    for i in range(1, 5):
        want = np.hypot(res.steady[f"Z{i}.1c"], res.steady[f"Z{i}.1s"])
        # the hall's 1/rev wander (2.2 N m of moment per 0.24 m of transducer spacing, tau
        # 1.5 rev) leaves a 32-rev mean about 3 N (1 sigma) off the noise-free value
        assert an.stats(f"Z{i}", 1).amp == pytest.approx(want, abs=10.0)
    assert hub.stats("Fz", 0).c == pytest.approx(res.thrust_N, rel=0.01)
    raw = rec.counts()
    assert raw.dtype == np.int16 and np.abs(raw.astype(int)).max() > 4000   # uses the range
    assert np.abs(raw.astype(int)).max() < 32767


def test_cli_simulate_summary_and_errors(tmp_path):
    runner = CliRunner()
    out = tmp_path / "s.tdx"
    r = runner.invoke(cli, ["simulate", "--scenario", "hart2-forward-flight", "--hhc",
                            "4:0.5:-0.2,3:0:0.3", "--revs", "4", "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert "4 revs of hart2-forward-flight" in r.output and len(r.output.strip().splitlines()) == 1
    assert read_tdx(out).controls["hhc_deg"]["4"] == [0.5, -0.2]
    for args, msg in ((["--scenario", "nope"], "known scenarios"),
                      (["--scenario", "ideal-hover", "--offsets", "1,x"], "--offsets"),
                      (["--scenario", "ideal-hover", "--offsets", "1,2"], "4 values"),
                      (["--scenario", "ideal-hover", "--hhc", "7:1:1"], "2..5"),
                      (["--scenario", "ideal-hover", "--hhc", "4:1"], "n:cos:sin")):
        r = runner.invoke(cli, ["simulate", *args, "-o", str(tmp_path / "x.tdx")])
        assert r.exit_code == 2, (args, r.output)
        assert msg in r.output and "Traceback" not in r.output
    r = runner.invoke(cli, ["simulate", "--scenario", "ideal-hover", "--revs", "0", "-o", "x.tdx"])
    assert r.exit_code == 2


def test_header_is_complete_and_scales_fit():
    for name in scenario_names():
        p = RotorPlant(name)
        h = p.header("TPX")
        assert h["test_point"] == "TPX" and h["samples_per_rev"] == 2048
        assert [c["name"] for c in h["channels"]] == p.channel_names
        assert np.array(h["balance"]["calibration"]).shape == (6, 7)
        r = p.run(4)
        peak = np.abs(r.counts.astype(int)).max(axis=(0, 1))
        assert np.all(peak < 32767), name
        if name != "ideal-hover":      # a clean rotor has no 1/rev to fill the range
            assert np.all(peak[:4] > 2000), (name, peak)
