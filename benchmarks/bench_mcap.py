"""Benchmark: MCAP archive write and read against the .tdx they come from.

On a 16-channel, S = 2048, --revs revolution recording (realistic signal: harmonics plus
ADC noise), in one run:

- baseline: ``read_tdx`` + all counts (memory-mapped, CRC-checked) and a plain
  ``zstandard.compress`` of the .tdx bytes (the cost of compression alone);
- ``write_mcap`` for zstd, lz4 and none: wall time, MS/s, archive size against the .tdx;
- ``read_mcap`` (every CRC checked) of each archive: wall time, MS/s.

Median of --repeats. Usage::

    python benchmarks/bench_mcap.py [--revs 1000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from hhcctl.formats.mcap_archive import read_mcap, write_mcap
from hhcctl.formats.tedas import TdxWriter, read_tdx

S, C = 2048, 16


def make_recording(path: Path, revs: int) -> None:
    hdr = {"format": "tedas-like", "version": 1, "samples_per_rev": S,
           "start_utc": "2026-01-01T00:00:00Z", "test_point": "BENCH",
           "rotor": {"blades": 4, "nominal_hz": 17.5},
           "channels": [{"name": f"C{i + 1}", "unit": "N", "scale": 0.01, "offset": 0.0,
                         "kind": "balance"} for i in range(C)], "controls": {}}
    rng = np.random.default_rng(0)
    psi = 2 * np.pi * np.arange(S) / S
    shape = sum(a * np.cos(n * psi + n) for n, a in ((1, 3000), (2, 500), (4, 1500), (8, 200)))
    with TdxWriter(path, hdr) as w:
        for start in range(0, revs, 100):
            n = min(100, revs - start)
            x = shape[None, :, None] * (1 + 0.05 * np.arange(C))[None, None, :]
            x = x + rng.normal(0, 30, (n, S, C))
            w.write(np.round(x).astype(np.int16))


def timed(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--revs", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    import zstandard

    with tempfile.TemporaryDirectory() as tmp:
        tdx = Path(tmp) / "bench.tdx"
        make_recording(tdx, args.revs)
        ms = args.revs * S * C / 1e6  # mega-samples
        size = tdx.stat().st_size
        t_read, _ = timed(lambda: read_tdx(tdx).counts(), args.repeats)
        raw = tdx.read_bytes()
        t_z, z = timed(lambda: zstandard.compress(raw), args.repeats)
        print(f"recording: {args.revs} revs x {S} x {C} ch = {ms:.1f} MS, .tdx {size / 1e6:.1f} MB")
        print(f"baseline read_tdx + counts      {t_read:7.3f} s  {ms / t_read:8.1f} MS/s")
        print(f"baseline zstandard.compress     {t_z:7.3f} s  {ms / t_z:8.1f} MS/s"
              f"  {len(z) / size:5.2f} x .tdx")
        for comp in ("zstd", "lz4", "none"):
            out = Path(tmp) / f"bench_{comp}.mcap"
            t_w, res = timed(lambda: write_mcap(tdx, out, compression=comp), args.repeats)
            t_r, rec = timed(lambda: read_mcap(out).counts(), args.repeats)
            print(f"write_mcap {comp:<5}                {t_w:7.3f} s  {ms / t_w:8.1f} MS/s"
                  f"  {res.bytes_written / size:5.2f} x .tdx  ({res.chunks} chunks)")
            print(f"read_mcap  {comp:<5} (CRCs checked)  {t_r:7.3f} s  {ms / t_r:8.1f} MS/s"
                  f"  {t_r / t_read:5.1f} x read_tdx")


if __name__ == "__main__":
    main()
