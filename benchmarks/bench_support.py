"""What the benchmark scripts share: a synthetic recording, timing, peak RSS of a process.

Import it from a script in this folder (``from bench_support import ...``); the folder
is on ``sys.path`` when a script here runs.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from hhcctl.formats.tedas import TdxWriter

__all__ = ["S", "C", "make_recording", "median_time", "peak_rss_mb"]

#: Samples per revolution and channels of the benchmark recording (a TEDAS-like export).
S, C = 2048, 16

#: Runs argv[1:] as a child process and prints its peak RSS in kB (Linux ru_maxrss).
_PEAK = r'''
import resource, subprocess, sys
subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, check=True)
print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
'''


def make_recording(path: Path, revs: int, *, seed: int = 0) -> None:
    """A 16-channel recording with 1, 2, 4 and 8/rev content and noise, streamed to disk."""
    hdr = {"format": "tedas-like", "version": 1, "samples_per_rev": S,
           "start_utc": "2026-01-01T00:00:00Z", "test_point": "BENCH",
           "rotor": {"blades": 4, "nominal_hz": 17.5},
           "channels": [{"name": f"C{i + 1}", "unit": "N", "scale": 0.01, "offset": 0.0,
                         "kind": "balance"} for i in range(C)], "controls": {}}
    rng = np.random.default_rng(seed)
    psi = 2 * np.pi * np.arange(S) / S
    shape = sum(a * np.cos(n * psi + n) for n, a in ((1, 3000), (2, 500), (4, 1500), (8, 200)))
    gain = (1 + 0.05 * np.arange(C))[None, None, :]
    with TdxWriter(path, hdr) as w:
        for start in range(0, revs, 100):
            n = min(100, revs - start)
            x = shape[None, :, None] * gain + rng.normal(0, 30, (n, S, C))
            w.write(np.round(x).astype(np.int16))


def median_time(fn, repeats: int, *, warmup: bool = True) -> tuple[float, object]:
    """Median wall time (s) of ``fn()`` over ``repeats`` calls, and the last result."""
    if warmup:
        fn()
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def peak_rss_mb(cmd: list[str]) -> tuple[float, float]:
    """Peak RSS (MB) and wall time (s) of ``cmd`` run as a fresh process."""
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", _PEAK] + list(cmd), capture_output=True,
                         text=True, check=True).stdout
    return int(out.strip()) / 1024, time.perf_counter() - t0
