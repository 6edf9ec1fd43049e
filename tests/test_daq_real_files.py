"""hhcctl import and inspect on what real DAQs write and on real mistakes (issue 21): wrong
tacho channels, vendor channel kinds, odd names, German-locale CSV. Every refusal is one
line naming the file, the channel and the measured fact, exit 2, nothing left under the
output name."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from hhcctl.cli import cli

from daq_signals import azimuth, loads, tacho
from test_daq_import import write_csv, write_mf4, write_tdms

pytest.importorskip("asammdf")
pytest.importorskip("nptdms")


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def refused(r, out, *words):
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("hhcctl: error: "), r.output
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert not out.exists()
    assert not list(out.parent.glob(f".{out.name}*"))
    return lines[0]


def rig(fs, seconds, **extra):
    t = np.arange(int(seconds * fs)) / fs
    psi = azimuth(t)
    chans = {"ai0": (loads(psi, "Z1"), "N"), "ai1": (loads(psi, "Z2"), "N"),
             "tacho": (tacho(psi, width_rad=0.02), "V")}
    chans.update({k: (v(t), u) for k, (v, u) in extra.items()})
    return t, chans


# -- a tacho must look like a rotor's tacho ------------------------------------------
def test_a_tacho_that_never_fired_is_refused_as_noise(tmp_path):
    rng = np.random.default_rng(3)
    t, chans = rig(20000, 2.0, dead=(lambda t: rng.normal(0, 0.05, len(t)), "V"))
    src = write_mf4(tmp_path / "dead.mf4", [(t, chans)])
    out = tmp_path / "o.tdx"
    line = refused(run("import", src, "--tacho", "dead", "-o", out), out,
                   "dead.mf4", "'dead'", "noise rms apart", "inspect")
    assert "at least 25" in line


def test_a_50khz_noise_channel_is_refused_as_noise(tmp_path):
    rng = np.random.default_rng(4)
    t, chans = rig(50000, 1.0, hiss=(lambda t: rng.normal(0, 1.0, len(t)), "V"))
    src = write_tdms(tmp_path / "hiss.tdms", 50000, chans)
    out = tmp_path / "o.tdx"
    refused(run("import", src, "--tacho", "hiss", "-o", out), out, "hiss.tdms", "'hiss'",
            "noise")


def test_a_1khz_digital_line_is_refused_by_the_rotor_band(tmp_path):
    t, chans = rig(20000, 1.0, line=(lambda t: 5.0 * ((t * 1000) % 1 < 0.5), "V"))
    src = write_mf4(tmp_path / "dig.mf4", [(t, chans)])
    out = tmp_path / "o.tdx"
    line = refused(run("import", src, "--tacho", "line", "-o", out), out, "dig.mf4", "'line'",
                   "1000 Hz", "0.5-100 Hz", "default band")
    # with the rotor's nominal speed the band is the rotor's own
    line = refused(run("import", src, "--tacho", "line", "--rotor-hz", 17.5, "-o", out), out,
                   "17.32-17.68 Hz", "--rotor-hz 17.5")
    assert "--pulses-per-rev" not in line  # 1000/17.5 is not a whole number of pulses


def test_a_fast_line_with_few_samples_per_revolution_is_refused(tmp_path):
    # 90 Hz square wave at 1 kHz: inside the default band, 11 samples per revolution
    t, chans = rig(1000, 4.0, sq=(lambda t: 5.0 * ((t * 90.0) % 1 < 0.5), "V"))
    del chans["tacho"]
    src = write_csv(tmp_path / "slow.csv", t, chans)
    out = tmp_path / "o.tdx"
    refused(run("import", src, "--tacho", "sq", "-o", out), out, "slow.csv", "'sq'",
            "samples of", "harmonics up to 5/rev need at least 12")


def test_several_pulses_per_rev_suggests_the_option(tmp_path):
    t, chans = rig(20000, 2.0)
    psi = azimuth(t)
    chans["tacho"] = (np.maximum.reduce([tacho(psi + k * np.pi / 2, width_rad=0.02)
                                         for k in range(4)]), "V")
    src = write_mf4(tmp_path / "four.mf4", [(t, chans)])
    out = tmp_path / "o.tdx"
    refused(run("import", src, "--tacho", "tacho", "--rotor-hz", 17.5, "-o", out), out,
            "70 Hz", "try --pulses-per-rev 4")
    assert run("import", src, "--tacho", "tacho", "--rotor-hz", 17.5, "--pulses-per-rev", 4,
               "-o", out).exit_code == 0


def test_mostly_missing_pulses_are_refused(tmp_path):
    t, chans = rig(20000, 3.0)
    psi = azimuth(t)
    chans["tacho"] = (tacho(psi, width_rad=0.02, drop=tuple(range(1, 50, 3))), "V")
    src = write_mf4(tmp_path / "gappy.mf4", [(t, chans)])
    out = tmp_path / "o.tdx"
    refused(run("import", src, "--tacho", "tacho", "-o", out), out, "gappy.mf4",
            "missing or spurious pulses", "at most 25%")


def test_the_header_says_which_band_and_noise_were_used(tmp_path):
    from hhcctl.formats.tedas import read_tdx
    t, chans = rig(20000, 1.0)
    rng = np.random.default_rng(5)
    chans["tacho"] = (chans["tacho"][0] + rng.normal(0, 0.02, len(t)), "V")
    src = write_mf4(tmp_path / "ok.mf4", [(t, chans)])
    out = tmp_path / "ok.tdx"
    r = run("import", src, "--tacho", "tacho", "-o", out)
    assert r.exit_code == 0, r.output
    imp = read_tdx(out).header["import"]
    assert imp["settings"]["rotor_band_from"] == "default"
    assert imp["settings"]["rotor_band_hz"] == [0.5, 100.0]
    assert abs(imp["tacho"]["noise_rms"] / 0.02 - 1) < 0.1  # the robust noise estimate
    r = run("import", src, "--tacho", "tacho", "--rotor-hz", 17.5, "-o", out)
    assert r.exit_code == 0, r.output
    s = read_tdx(out).header["import"]["settings"]
    assert s["rotor_band_from"] == "--rotor-hz" and s["nominal_hz_from"] == "--rotor-hz"
