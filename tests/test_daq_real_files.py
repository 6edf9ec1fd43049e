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


# -- every channel kind a vendor file holds ---------------------------------------------
def vendor_mf4(path, t, chans, invalid=None):
    """An MF4 as CANape-like tools write it: the numeric channels of ``chans`` in one
    group, plus a string channel with empty samples, a byte array, CAN bus frames, a
    value-to-text state, a structure and a channel with invalidation bits, some in groups
    of their own at other rates."""
    from asammdf import MDF, Signal
    from asammdf.blocks.source_utils import Source

    n = len(t)
    m = MDF(version="4.10")
    m.append([Signal(v, t, name=k, unit=u) for k, (v, u) in chans.items()])
    ts = t[::10]
    m.append([Signal(np.array([b"", b"gear 3"] * (len(ts) // 2) + [b""] * (len(ts) % 2)), ts,
                     name="comment", encoding="utf-8"),
              Signal(np.zeros((len(ts), 8), np.uint8), ts, name="raw_bytes"),
              Signal(np.arange(len(ts)) % 3, ts, name="state",
                     conversion={"val_0": 0, "text_0": "OFF", "val_1": 1, "text_1": "ON",
                                 "val_2": 2, "text_2": "ERR"}),
              Signal(np.rec.fromarrays([np.arange(len(ts), dtype=np.uint32), np.ones(len(ts))],
                                       names="counter,level"), ts, name="packed")])
    tc = t[::50]
    frames = np.rec.fromarrays(
        [np.ones(len(tc), np.uint8), np.full(len(tc), 0x1A0, np.uint32),
         np.full(len(tc), 8, np.uint8), np.zeros((len(tc), 8), np.uint8)],
        dtype=[("CAN_DataFrame.BusChannel", "u1"), ("CAN_DataFrame.ID", "<u4"),
               ("CAN_DataFrame.DLC", "u1"), ("CAN_DataFrame.DataBytes", "u1", (8,))])
    can = Source("CAN1", "CAN1", "", Source.SOURCE_BUS, Source.BUS_TYPE_CAN)
    m.append([Signal(frames, tc, name="CAN_DataFrame", source=can)], acq_name="CAN1",
             acq_source=can)
    bits = np.zeros(n, bool) if invalid is None else invalid
    m.append([Signal(np.cos(t), t, name="flagged", invalidation_bits=bits)])
    m.save(path, overwrite=True)
    m.close()
    return path


@pytest.fixture
def vendor(tmp_path):
    t, chans = rig(20000, 1.0)
    return t, chans, vendor_mf4(tmp_path / "canape.mf4", t, chans)


def test_inspect_lists_every_kind_and_never_reads_text_as_numbers(vendor):
    import json
    _, _, src = vendor
    r = run("inspect", src)
    assert r.exit_code == 0, r.output  # was: exit 3, could not convert string to float
    doc = json.loads(run("inspect", src, "--json").output)
    kinds = {c["name"]: c["kind"] for c in doc["channels"]}
    assert kinds["ai0"] == "numeric" and kinds["tacho"] == "numeric"
    assert kinds["comment"] == "string" and kinds["raw_bytes"] == "byte array"
    assert kinds["state"] == "value-to-text" and kinds["packed"] == "structure"
    assert kinds["counter"] == "numeric"  # a structure's members are channels of their own
    assert kinds["CAN_DataFrame"] == kinds["CAN_DataFrame.ID"] == "bus frame"
    assert kinds["flagged"] == "numeric, invalidation bits"
    assert [c["index"] for c in doc["channels"]] == list(range(1, len(kinds) + 1))
    assert doc["tacho_candidates"] == ["tacho"]
    for c in doc["channels"]:
        assert (c["not_imported"] is None) == c["kind"].startswith("numeric"), c
        assert c["kind"] in r.output
    assert "not imported, not numeric" in r.output


def test_import_takes_numeric_channels_and_says_why_not_others(vendor, tmp_path):
    from hhcctl.formats.tedas import read_tdx
    _, _, src = vendor
    out = tmp_path / "o.tdx"
    for bad, kind in (("comment", "string"), ("raw_bytes", "byte array"),
                      ("CAN_DataFrame.ID", "bus frame"), ("state", "value-to-text"),
                      ("packed", "structure")):
        refused(run("import", src, "--tacho", "tacho", "--channels", f"X={bad}", "-o", out),
                out, "canape.mf4", repr(bad), f"is a {kind} channel", "only numeric")
    refused(run("import", src, "--tacho", "comment", "-o", out), out, "tacho channel 'comment'",
            "string")
    r = run("import", src, "--tacho", "tacho", "-o", out)
    assert r.exit_code == 0, r.output
    assert sorted(read_tdx(out).channel_names) == ["ai0", "ai1", "counter", "flagged", "level"]
    assert r.output.count("left out, not numeric") == 1 and "comment (string)" in r.output


def test_invalid_samples_are_refused_where_they_are(tmp_path):
    t, chans = rig(20000, 1.0)
    bits = np.zeros(len(t), bool)
    bits[[4321, 9000]] = True
    src = vendor_mf4(tmp_path / "inv.mf4", t, chans, invalid=bits)
    out = tmp_path / "o.tdx"
    refused(run("import", src, "--tacho", "tacho", "--channels", "flagged", "-o", out), out,
            "channel flagged", "2 sample(s) marked invalid", "at sample 4321")
    assert run("import", src, "--tacho", "tacho", "--channels", "ai0", "-o", out).exit_code == 0


def test_index_numbers_select_tacho_and_channels(vendor, tmp_path):
    import json
    from hhcctl.formats.tedas import read_tdx
    _, _, src = vendor
    idx = {c["name"]: c["index"]
           for c in json.loads(run("inspect", src, "--json").output)["channels"]}
    out = tmp_path / "o.tdx"
    r = run("import", src, "--tacho", idx["tacho"], "--channels",
            f"Z1={idx['ai0']},#{idx['ai1']}", "-o", out)
    assert r.exit_code == 0, r.output
    rec = read_tdx(out)
    assert rec.channel_names == ["Z1", "ai1"]
    assert rec.header["import"]["settings"]["tacho"] == "tacho"
    assert rec.header["import"]["settings"]["channels"] == {"Z1": "ai0", "ai1": "ai1"}


# -- shell-safe suggestions, warnings once -------------------------------------------------
def test_labview_names_are_quoted_and_the_suggestion_pastes(tmp_path):
    import shlex
    fs = 20000
    t, chans = rig(fs, 1.0)
    long = "07/09/2012 06:58:23 PM - Digital Input - All Data/Dev1_port3_line7 - line 0"
    chans = {"ai0": chans["ai0"], long: chans["tacho"]}
    src = write_tdms(tmp_path / "lab view.tdms", fs, chans)
    r = run("inspect", src)
    assert r.exit_code == 0, r.output
    lines = r.output.splitlines()
    rows = [ln for ln in lines if ln[:6].strip().isdigit()]
    assert [ln.split()[0] for ln in rows] == ["1", "2"]
    assert rows[0].endswith("ai0") and rows[1].endswith(long)
    # the name last: a long one does not push the other columns out of line
    assert rows[0].index("20000") == rows[1].index("20000")
    cmd = [ln.split("to import: ", 1)[1] for ln in lines if "to import: " in ln][0]
    argv = shlex.split(cmd)
    assert argv[:2] == ["hhcctl", "import"] and argv[argv.index("--tacho") + 1] == long
    argv[argv.index("-o") + 1] = str(tmp_path / "pasted.tdx")
    r = run(*argv[1:])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "pasted.tdx").exists()


def test_a_warning_for_several_channels_is_printed_once(tmp_path):
    t, chans = rig(20000, 1.0)
    chans.update({f"ai{i}": (loads(azimuth(t), "Z1") * i, "N") for i in range(2, 6)})
    src = write_mf4(tmp_path / "six.mf4", [(t, chans)])
    r = run("import", src, "--tacho", "tacho", "-o", tmp_path / "o.tdx")
    assert r.exit_code == 0, r.output
    warn = [ln for ln in r.output.splitlines() if "below S*f" in ln]
    assert len(warn) == 1, r.output
    assert "channels ai0, ai1, ai2, ai3, ai4, ai5 sampled at 20000 Hz" in warn[0]
