"""Benchmark: analysis against the FFT limit, its cost slopes, text vs JSON, memory.

All figures are measured in one run against a baseline measured in the same run (the
machine may be loaded; the ratios are what the issues ask for):

1. **Throughput** (issue 22): ``analyze(path)`` with its defaults (interference search on),
   end to end from the file to the result, in this process, against a plain numpy
   ``rfft`` over each revolution of the same number of float64 samples already in memory
   (median of --repeats each). Goal: throughput >= 0.4 x the rfft's.
2. **Equivalence**: the per-revolution coefficients against the float64 FFT of the
   physical samples (:func:`block_coefficients`, the previous implementation's method),
   largest difference in N. Goal: <= 1e-6 N.
3. **Cost slopes** (issue 26): analysis time against channels, harmonics and revolutions
   (each doubled or quadrupled from a base), as the log-log slope over the range and over
   the last step (1 = linear; below 1 where fixed costs still weigh).
4. **Text vs JSON** (issue 26): ``hhcctl analyze --hub --signals <all 8> --harmonics
   0-1023`` of the sample recording (13 signals), text against ``--json``, fresh
   processes, interleaved. Goal: within 1.5x.
5. **Memory**: peak RSS of ``hhcctl analyze --json`` on a one-hour recording (17.5 Hz,
   63,000 revolutions, --memory-channels channels), a fresh process.

Usage::

    python benchmarks/bench_analysis.py [--repeats 5] [--skip-memory] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench_support import C, S, make_recording, median_time, peak_rss_mb

from hhcctl.formats.opening import open_recording
from hhcctl.formats.tedas import TdxWriter
from hhcctl.pipelines.analysis import analyze
from hhcctl.pipelines.harmonics import block_coefficients

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_data" / "paper-hover-tracking.tdx"


def _rfft_baseline(revs: int, channels: int, repeats: int) -> float:
    x = np.random.default_rng(1).normal(size=(revs, S, channels))
    t, _ = median_time(lambda: np.fft.rfft(x, axis=1), repeats)
    return t


def _slope(sizes, times) -> float:
    return float(np.polyfit(np.log(sizes), np.log(times), 1)[0])


def _write_synthetic(path: Path, revs: int, channels: int, samples: int = S) -> None:
    """A recording of 1, 2, 4/rev content plus noise, from one noise block tiled (fast)."""
    hdr = {"format": "tedas-like", "version": 1, "samples_per_rev": samples,
           "start_utc": "2026-01-01T00:00:00Z", "test_point": "BENCH",
           "rotor": {"blades": 4, "nominal_hz": 17.5},
           "channels": [{"name": f"C{i + 1}", "unit": "N", "scale": 0.01, "offset": 0.0,
                         "kind": "balance"} for i in range(channels)], "controls": {}}
    rng = np.random.default_rng(2)
    psi = 2 * np.pi * np.arange(samples) / samples
    shape = sum(a * np.cos(n * psi + n) for n, a in ((1, 3000), (2, 500), (4, 1500)))
    block = 97  # revolutions per noise block (odd, so the tiling is not an order)
    base = np.round(shape[None, :, None] + rng.normal(0, 30, (block, samples, channels)))
    base = base.astype(np.int16)
    with TdxWriter(path, hdr) as w:
        for start in range(0, revs, block):
            w.write(base[:min(block, revs - start)])


def throughput(d: Path, revs: int, repeats: int) -> dict:
    rec_path = d / "bench.tdx"
    make_recording(rec_path, revs)
    t_base = _rfft_baseline(revs, C, repeats)
    t_on, res = median_time(lambda: analyze(str(rec_path)), repeats)
    t_off, _ = median_time(lambda: analyze(str(rec_path), interference=False), repeats)
    t_open, _ = median_time(lambda: open_recording(str(rec_path)), repeats)
    # Equivalence with the float64 FFT of the physical samples, revolution by revolution.
    rec = open_recording(str(rec_path))
    worst = 0.0
    for start in range(0, rec.n_revolutions, 64):
        sl = slice(start, start + 64)
        c, s = block_coefficients(rec.physical(sl), res.harmonics)
        worst = max(worst, float(np.abs(c - res.c[sl]).max()), float(np.abs(s - res.s[sl]).max()))
    samples = revs * S * C
    rec_path.unlink()
    return {"recording": f"{C} channels x {revs} revolutions x {S}/rev",
            "samples_MS": samples / 1e6, "numpy_rfft_in_memory_s": t_base,
            "analyze_s": t_on, "analyze_no_interference_s": t_off, "open_s": t_open,
            "ratio": t_base / t_on, "ratio_no_interference": t_base / t_off, "goal_ratio": 0.4,
            "analyze_MS_per_s": samples / t_on / 1e6, "rfft_MS_per_s": samples / t_base / 1e6,
            "max_coefficient_difference_N": worst, "goal_difference_N": 1e-6}


def slopes(d: Path, repeats: int) -> dict:
    out = {}
    base_r, base_c, base_k = 500, 4, 6

    def timed(revs, channels, k):
        p = d / f"s{revs}_{channels}.tdx"
        if not p.exists():
            _write_synthetic(p, revs, channels)
        # the fastest of the repeats: on a shared machine the load only ever adds time
        times = []
        for _ in range(max(3, repeats)):
            t0 = time.perf_counter()
            analyze(str(p), harmonics=range(k))
            times.append(time.perf_counter() - t0)
        return min(times)
    for name, sizes, fn in (
            ("revolutions", [base_r, 2 * base_r, 4 * base_r], lambda n: timed(n, base_c, base_k)),
            ("channels", [base_c, 2 * base_c, 4 * base_c], lambda n: timed(base_r, n, base_k)),
            ("harmonics", [base_k, 4 * base_k, 16 * base_k, 64 * base_k],
             lambda n: timed(base_r, base_c, n))):
        times = [fn(n) for n in sizes]
        # over the whole range (fixed costs such as the known-line tests pull it below 1)
        # and over the last doubling (or quadrupling), where the growing part dominates
        out[name] = {"sizes": sizes, "seconds": times, "slope": _slope(sizes, times),
                     "slope_last": _slope(sizes[-2:], times[-2:])}
    return out


def text_vs_json(repeats: int) -> dict:
    # the sample's 8 channels and the 5 hub loads: 13 signals x 1024 orders
    cmd = [sys.executable, "-m", "hhcctl.cli", "analyze", str(SAMPLE), "--hub",
           "--signals", "Z1,Z2,Z3,Z4,X1,X2,Y1,P1", "--harmonics", "0-1023"]

    def run(extra):
        t0 = time.perf_counter()
        subprocess.run(cmd + extra, stdout=subprocess.DEVNULL, check=True)
        return time.perf_counter() - t0
    run([])
    text_t, json_t = [], []
    for _ in range(max(3, repeats)):   # interleaved, so a load change hits both alike
        text_t.append(run([]))
        json_t.append(run(["--json"]))
    t_text, t_json = statistics.median(text_t), statistics.median(json_t)
    return {"signals": 13, "harmonics": 1024, "text_s": t_text, "json_s": t_json,
            "ratio": max(t_text, t_json) / min(t_text, t_json), "goal_ratio": 1.5}


def memory(d: Path, channels: int) -> dict:
    revs = int(17.5 * 3600)
    big = d / "hour.tdx"
    _write_synthetic(big, revs, channels)
    peak_mb, wall = peak_rss_mb([sys.executable, "-m", "hhcctl.cli", "analyze", str(big), "--json"])
    size = big.stat().st_size
    big.unlink()
    return {"recording_GB": size / 1e9, "revolutions": revs, "channels": channels,
            "peak_rss_MB": peak_mb, "wall_s": wall, "goal_MB": 300}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--revs", type=int, default=1000)
    ap.add_argument("--memory-channels", type=int, default=8)
    ap.add_argument("--skip-memory", action="store_true")
    ap.add_argument("--skip-slopes", action="store_true")
    ap.add_argument("--skip-text", action="store_true")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args()
    out = {"load_average": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_DIR")) as tmp:
        d = Path(tmp)
        out["throughput"] = throughput(d, args.revs, args.repeats)
        if not args.skip_slopes:
            out["slopes"] = slopes(d, args.repeats)
        if not args.skip_text:
            out["text_vs_json"] = text_vs_json(args.repeats)
        if not args.skip_memory:
            out["memory"] = memory(d, args.memory_channels)
    out["load_average_end"] = os.getloadavg()[0]
    if args.json:
        print(json.dumps(out, indent=1))
        return
    t = out["throughput"]
    print(f"load average at start {out['load_average']:.1f}, at end {out['load_average_end']:.1f}")
    print(f"analysis of {t['recording']} ({t['samples_MS']:.1f} MS), median of {args.repeats}:")
    print(f"  numpy rfft of the same float64 samples in memory  {t['numpy_rfft_in_memory_s'] * 1e3:8.1f} ms"
          f"  ({t['rfft_MS_per_s']:.0f} MS/s)")
    print(f"  analyze(path), defaults, file to result           {t['analyze_s'] * 1e3:8.1f} ms"
          f"  ({t['analyze_MS_per_s']:.0f} MS/s)  ratio {t['ratio']:.2f} (goal >= 0.4)")
    print(f"  analyze(path, interference=False)                 {t['analyze_no_interference_s'] * 1e3:8.1f} ms"
          f"  ratio {t['ratio_no_interference']:.2f}")
    print(f"  of which open_recording (header, CRC scan)        {t['open_s'] * 1e3:8.1f} ms")
    print(f"  largest coefficient difference to the float64 FFT  {t['max_coefficient_difference_N']:.1e} N"
          " (goal <= 1e-6 N)")
    if "slopes" in out:
        print("cost slopes (log-log; 1 = linear):")
        for name, v in out["slopes"].items():
            pts = ", ".join(f"{n}: {s * 1e3:.0f} ms" for n, s in zip(v["sizes"], v["seconds"]))
            print(f"  {name:12s} {v['slope']:5.2f}, last step {v['slope_last']:5.2f}   ({pts})")
    if "text_vs_json" in out:
        v = out["text_vs_json"]
        print(f"analyze --hub --harmonics 0-1023 (13 signals): text {v['text_s']:.2f} s, "
              f"--json {v['json_s']:.2f} s, ratio {v['ratio']:.2f} (goal <= 1.5)")
    if "memory" in out:
        m = out["memory"]
        print(f"one-hour recording ({m['revolutions']} revs x {m['channels']} channels, "
              f"{m['recording_GB']:.2f} GB): peak RSS {m['peak_rss_MB']:.0f} MB "
              f"(goal < 300 MB), {m['wall_s']:.1f} s")


if __name__ == "__main__":
    main()
