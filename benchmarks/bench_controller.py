"""Controller benchmark: step time per backend, circle-vs-l1 gain, ``hhcctl solve`` cold start.

Run: ``python benchmarks/bench_controller.py [--quick]``.

1. Controller step (build of the step's vectors + solve + independent verification, in
   process, with the Controller set up once for a fixed T) for 4, 8, 16 and 32 controls
   (HHC-like: pairs under the l1 limit, as many load rows as controls, limits active),
   median and p99 for every installed backend; the baseline is DAQP's own ``daqp.solve``
   on the same QP (solve only), measured in the same run. Also the cold step (Controller
   construction from T + step).
2. The circle form's gain over the l1 form in the achieved weighted load norm
   ``sqrt(F^T W_F F)``, averaged over random instances whose l1 limits are active.
3. ``hhcctl solve`` from a cold start (a new process), against ``python -c pass``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from hhcctl.pipelines.controller import ControlSpec, Controller  # noqa: E402
from hhcctl.pipelines.solvers import available  # noqa: E402


def _problem(n, seed=0):
    rng = np.random.default_rng(seed)
    labels = [f"theta_{2 + k // 2}{'cs'[k % 2]}" for k in range(n)]
    rows = [f"L{k // 2}.4{'cs'[k % 2]}" for k in range(n)]
    T = rng.normal(size=(n, n)) * 100
    F = rng.normal(size=n) * 200               # large loads: the 0.2 deg limits bind
    return labels, rows, T, F


def _times(fn, reps):
    fn()
    out = np.empty(reps)
    for i in range(reps):
        t0 = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t0
    return out


def bench_steps(quick):
    import daqp

    print("1. controller step = instance + solve + verify (us): median / p99")
    sizes = (4, 8, 16, 32)
    backends = available()
    header = f"{'backend':<22}" + "".join(f"{n:>18}" for n in sizes)
    print(header)
    base, ws = {}, {}
    results = {}
    for n in sizes:
        labels, rows, T, F = _problem(n)
        spec = ControlSpec("hhc", labels, rows, T, 0.2)
        ctrl = Controller(spec, "daqp")
        q, h, b = ctrl.instance(F, np.zeros(n))
        H, G = ctrl.qp.P, ctrl.qp.G
        bl = np.full(G.shape[0], -1e30)
        sense = np.zeros(G.shape[0], dtype=np.int32)
        t = _times(lambda: daqp.solve(H, q, G, h, bl, sense), 200 if quick else 2000)
        base[n] = (np.median(t), np.percentile(t, 99))
        # DAQP's workspace API (what the daqp backend calls): update + solve only
        model = daqp.Model()
        model.setup(H, q, G, h, bl, sense.copy())

        def ws_solve():
            model.update(f=q, bupper=h, sense=sense)
            return model.solve()

        t = _times(ws_solve, 200 if quick else 2000)
        ws[n] = (np.median(t), np.percentile(t, 99))
    print(f"{'daqp.solve (baseline)':<22}" + "".join(
        f"{base[n][0] * 1e6:9.1f} /{base[n][1] * 1e6:7.1f}" for n in sizes))
    print(f"{'daqp.Model update+solve':<22}" + "".join(
        f"{ws[n][0] * 1e6:9.1f} /{ws[n][1] * 1e6:7.1f}" for n in sizes))
    for name in backends:
        row = []
        for n in sizes:
            labels, rows, T, F = _problem(n)
            spec = ControlSpec("hhc", labels, rows, T, 0.2)
            reps = 30 if (quick or name in ("interior-point",) or "osqp" in name
                          or "proxqp" in name) else (3000 if name == "daqp" else 300)
            try:
                ctrl = Controller(spec, name)
                g0 = np.zeros(n)
                t = _times(lambda: ctrl.step(F, g0), reps)
                results[(name, n)] = np.median(t)
                row.append(f"{np.median(t) * 1e6:9.1f} /{np.percentile(t, 99) * 1e6:7.1f}")
            except Exception as exc:  # a backend that fails verification is reported
                row.append(f"{'failed':>18}")
                results[(name, n)] = None
                print(f"  {name} n={n}: {type(exc).__name__}: {exc}")
        print(f"{name:<22}" + "".join(row))
    # the target, measured interleaved so that machine load hits both alike
    labels, rows, T, F = _problem(8)
    ctrl = Controller(ControlSpec("hhc", labels, rows, T, 0.2), "daqp")
    q, h, b = ctrl.instance(F, np.zeros(8))
    H, G = ctrl.qp.P, ctrl.qp.G
    bl = np.full(G.shape[0], -1e30)
    sense = np.zeros(G.shape[0], dtype=np.int32)
    g0 = np.zeros(8)
    reps = 2000 if quick else 20000
    tb, ts = np.empty(reps), np.empty(reps)
    for i in range(reps):
        t0 = time.perf_counter()
        daqp.solve(H, q, G, h, bl, sense)
        t1 = time.perf_counter()
        ctrl.step(F, g0)
        t2 = time.perf_counter()
        tb[i], ts[i] = t1 - t0, t2 - t1
    ratio = np.median(ts) / np.median(tb)
    print(f"target (8 controls, interleaved, {reps} pairs): daqp step median "
          f"{np.median(ts) * 1e6:.1f} us (p99 {np.percentile(ts, 99) * 1e6:.1f}) vs daqp.solve "
          f"{np.median(tb) * 1e6:.1f} us (p99 {np.percentile(tb, 99) * 1e6:.1f}): {ratio:.2f} x "
          f"({'meets' if ratio <= 3 else 'MISSES'} the 3 x target)")
    spec = ControlSpec("hhc", labels, rows, T, 0.2)
    cold = _times(lambda: Controller(spec, "daqp").step(F, np.zeros(8)), 50 if quick else 300)
    cold_c = _times(lambda: Controller(spec, "clarabel").step(F, np.zeros(8)),
                    30 if quick else 200)
    print(f"cold step (Controller(T) + step), 8 controls: daqp {np.median(cold) * 1e6:.1f} us, "
          f"clarabel {np.median(cold_c) * 1e6:.1f} us")
    print("step / daqp.solve (median), per backend: " + "; ".join(
        f"{name} " + " ".join(f"{results[(name, n)] / base[n][0]:.1f}"
                              if results[(name, n)] else "-" for n in sizes)
        for name in backends))
    best = min((v, k[0]) for k, v in results.items() if k[1] == 8 and v is not None)
    print(f"8 controls (table): fastest step {best[1]} {best[0] * 1e6:.1f} us = "
          f"{best[0] / base[8][0]:.2f} x daqp.solve ({base[8][0] * 1e6:.1f} us), "
          f"{best[0] / ws[8][0]:.2f} x DAQP's workspace solve "
          f"({ws[8][0] * 1e6:.1f} us); clarabel step {results[('clarabel', 8)] * 1e6:.1f} us "
          f"= {results[('clarabel', 8)] / base[8][0]:.1f} x")


def bench_circle(quick):
    print("\n2. circle vs l1: achieved weighted load norm sqrt(F^T W_F F)")
    rng = np.random.default_rng(7)
    gains, count = [], 0
    N = 60 if quick else 300
    labels = [f"theta_{2 + k // 2}{'cs'[k % 2]}" for k in range(8)]
    rows = [f"L{k // 2}.4{'cs'[k % 2]}" for k in range(8)]
    for i in range(N):
        T = rng.normal(size=(8, 8)) * 100
        F = rng.normal(size=8) * 100
        l1 = Controller(ControlSpec("hhc", labels, rows, T, 0.2), "clarabel").step(F, np.zeros(8))
        if not any(a.startswith("limit") for a in l1.active):
            continue
        ci = Controller(ControlSpec("hhc", labels, rows, T, 0.2, constraint="circle"),
                        "clarabel").step(F, np.zeros(8))
        n1, nc = np.linalg.norm(l1.F_pred), np.linalg.norm(ci.F_pred)
        gains.append(100 * (n1 - nc) / n1)
        count += 1
    g = np.array(gains)
    print(f"{count} of {N} instances with active limits: the circle form lowers the load norm "
          f"by {g.mean():.1f} % on average (median {np.median(g):.1f} %, max {g.max():.1f} %, "
          f"never worse: {bool(np.all(g > -1e-6))})")


def bench_cold_start(quick):
    print("\n3. 'hhcctl solve' cold start (new process)")
    from hhcctl.pipelines.excitation import make_schedule
    from hhcctl.pipelines.identification import identify
    from synthetic_plant import tracking_plant, write_recording, write_schedule

    d = Path(tempfile.mkdtemp())
    T, F0 = tracking_plant(0)
    paths = write_schedule(d, T, F0, make_schedule("tracking", 0.3, 10, seed=1).points)
    identify(paths, "tracking").write(d / "T.json")
    base = write_recording(d / "base.tdx", F0, np.zeros(4), start_utc="2026-01-02T00:00:00Z")
    exe = [sys.executable, "-c", "from hhcctl.cli import main; main()"]
    cmd = exe + ["solve", "--tmatrix", str(d / "T.json"), str(base), "--limit", "0.3",
                 "-o", str(d / "p.json")]
    env = dict(os.environ)
    reps = 3 if quick else 7

    def run(c):
        t0 = time.perf_counter()
        subprocess.run(c, check=True, capture_output=True, env=env)
        return time.perf_counter() - t0

    py = np.median([run([sys.executable, "-c", "pass"]) for _ in range(reps)])
    solve = np.median([run(cmd) for _ in range(reps)])
    daqp = np.median([run(cmd + ["--solver", "daqp"]) for _ in range(reps)])
    helpt = np.median([run(exe + ["--help"]) for _ in range(reps)])
    print(f"python -c pass {py * 1e3:.0f} ms; hhcctl --help {helpt * 1e3:.0f} ms; "
          f"hhcctl solve (clarabel) {solve * 1e3:.0f} ms; (daqp) {daqp * 1e3:.0f} ms")


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    bench_steps(a.quick)
    bench_circle(a.quick)
    bench_cold_start(a.quick)
