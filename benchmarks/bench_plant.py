"""Plant synthesis speed against real time (issue 3: >= 20x for 8 channels at 2048/rev).

Real time is the duration of the same revolutions at the rotor's 17.5 Hz. The plant runs
on one core (BLAS threads pinned to 1 before numpy loads). Reported: synthesis only
(``RotorPlant.run``), and synthesis plus writing the ``.tdx`` file.

Usage: python benchmarks/bench_plant.py [--revs N] [--scenario NAME]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--revs", type=int, default=700)
    ap.add_argument("--scenario", default="paper-hover-hhc")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    from hhcctl.formats.tedas import write_tdx
    from hhcctl.hil.plant import RotorPlant

    plant = RotorPlant(args.scenario)
    plant.run(8)                                   # warm caches
    real_s = args.revs / plant.scenario.rotor.nominal_hz
    best_run = best_all = float("inf")
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            r = plant.run(args.revs)
            t1 = time.perf_counter()
            write_tdx(Path(tmp) / "b.tdx", plant.header(), r.counts, rev_index=r.rev_index,
                      t_pulse_ns=r.t_pulse_ns, period_ns=r.period_ns, status=r.status)
            t2 = time.perf_counter()
            best_run = min(best_run, t1 - t0)
            best_all = min(best_all, t2 - t0)
    c = len(plant.channel_names)
    print(f"scenario {args.scenario}: {args.revs} revs x {plant.samples_per_rev} samples x {c} channels")
    print(f"real time            {real_s:8.3f} s")
    print(f"synthesis            {best_run:8.3f} s   {real_s / best_run:6.1f}x real time")
    print(f"synthesis + write    {best_all:8.3f} s   {real_s / best_all:6.1f}x real time")


if __name__ == "__main__":
    main()
