"""Benchmark: end-to-end analysis throughput and peak memory (issue: foundation).

Throughput: ``hhcctl analyze --json`` on a 16-channel, 1000-revolution recording
against a plain numpy script that reads the same file (np.fromfile) and runs one rfft,
both as fresh processes, in the same run (median of --repeats). Reports MS/s and the
real-time factor for a 250-channel TEDAS stream (250 ch x 2048/rev x 17.5 Hz = 8.96 MS/s).

Memory: peak RSS of ``hhcctl analyze --json`` on a recording of --size-gb (default 2 GB).

Usage::

    python benchmarks/bench_analysis.py [--repeats 5] [--size-gb 2.0] [--skip-memory]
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


from bench_support import C, S, make_recording, peak_rss_mb

TEDAS_RATE = 250 * 2048 * 17.5  # samples/s of a full 250-channel TEDAS stream

BASELINE = r'''
import sys, json, struct, numpy as np
p = sys.argv[1]
with open(p, "rb") as f:
    pre = f.read(16); hl = struct.unpack("<I", pre[8:12])[0]; h = json.loads(f.read(hl))
S = h["samples_per_rev"]; C = len(h["channels"])
dt = np.dtype([("head", "V24"), ("samples", "<i2", (S, C)), ("crc", "<u4")])
a = np.fromfile(p, dtype=dt, offset=16 + hl)
X = np.fft.rfft(a["samples"].astype(np.float64), axis=1)
print(X.shape)
'''

def timed(cmd) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, stdout=subprocess.DEVNULL, check=True)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--revs", type=int, default=1000)
    ap.add_argument("--size-gb", type=float, default=2.0)
    ap.add_argument("--skip-memory", action="store_true")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args()
    hhcctl = [sys.executable, "-m", "hhcctl.cli"]
    out = {}
    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_DIR")) as d:
        rec = Path(d) / "bench.tdx"
        make_recording(rec, args.revs)
        # one warm-up of each so both read from the page cache
        timed(hhcctl + ["analyze", str(rec), "--json"])
        timed([sys.executable, "-c", BASELINE, str(rec)])
        ours, base = [], []
        for _ in range(args.repeats):
            ours.append(timed(hhcctl + ["analyze", str(rec), "--json"]))
            base.append(timed([sys.executable, "-c", BASELINE, str(rec)]))
        t_ours, t_base = statistics.median(ours), statistics.median(base)
        samples = args.revs * S * C
        out["throughput"] = {
            "recording": f"{C} channels x {args.revs} revolutions x {S}/rev ({rec.stat().st_size / 1e6:.1f} MB)",
            "hhcctl_analyze_s": t_ours, "numpy_read_rfft_s": t_base, "ratio": t_ours / t_base,
            "goal_ratio": 1.5, "MS_per_s": samples / t_ours / 1e6,
            "realtime_factor_250ch": samples / t_ours / TEDAS_RATE,
        }
        rec.unlink()
        if not args.skip_memory:
            big = Path(d) / "big.tdx"
            revs = int(args.size_gb * 1e9 // (24 + 2 * S * C + 4))
            make_recording(big, revs)
            peak_mb, _ = peak_rss_mb(hhcctl + ["analyze", str(big), "--json"])
            out["memory"] = {"recording_GB": big.stat().st_size / 1e9, "revolutions": revs,
                             "peak_rss_MB": peak_mb, "goal_MB": 300}
    if args.json:
        print(json.dumps(out, indent=1))
        return
    t = out["throughput"]
    print(f"analysis throughput on {t['recording']}:")
    print(f"  hhcctl analyze --json      {t['hhcctl_analyze_s'] * 1e3:8.1f} ms (median of {args.repeats})")
    print(f"  numpy read + one rfft      {t['numpy_read_rfft_s'] * 1e3:8.1f} ms")
    print(f"  ratio                      {t['ratio']:8.2f}  (goal <= 1.5)")
    print(f"  throughput                 {t['MS_per_s']:8.1f} MS/s, "
          f"{t['realtime_factor_250ch']:.1f}x real time for a 250-channel TEDAS stream (8.96 MS/s)")
    if "memory" in out:
        m = out["memory"]
        print(f"peak RSS analysing a {m['recording_GB']:.2f} GB recording ({m['revolutions']} revs): "
              f"{m['peak_rss_MB']:.0f} MB (goal < 300 MB)")


if __name__ == "__main__":
    main()
