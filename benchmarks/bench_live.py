"""Benchmark: a live client that stops reading for 10 s does not delay the loop's steps.

Runs the same short semi-closed loop (in process, emulated rig on loopback) three ways,
in the same run: without the live view (baseline), with the live view and run.mcap but
no client, and with a client that subscribes to everything and then stops reading for
10 s. Reports each loop phase's wall time (from the journal: start -> identified ->
each step's pushed -> step_result) and the ratio to the baseline; the publisher's
dropped/published counts show where the stalled client's messages went (the SDK drops
the client's oldest; the rig and the loop never wait).

Not a test (timings on a shared machine are noisy): compare the ratios.

Usage::

    python benchmarks/bench_live.py [--steps 2] [--pause 10] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from hhcctl.hil.keys import generate_key  # noqa: E402
from hhcctl.hil.server import start_in_thread  # noqa: E402
from hhcctl.journal import read_journal  # noqa: E402
from hhcctl.live.session import open_session  # noqa: E402
from hhcctl.live.topics import log_time_of  # noqa: E402
from hhcctl.loop.semi_closed import LoopSettings, run_loop  # noqa: E402


def _phases(wd: Path) -> dict:
    entries = read_journal(wd / "journal.jsonl").entries
    t = {}
    start = log_time_of(entries[0])
    for e in entries:
        ev = e["event"]
        if ev == "identified":
            t["identification_s"] = (log_time_of(e) - start) / 1e9
        if ev == "pushed":
            t[f"push_{e.get('step')}"] = log_time_of(e)
        if ev == "step_result":
            k = e.get("step")
            t[f"step_{k}_s"] = (log_time_of(e) - t.pop(f"push_{k}")) / 1e9
    t["total_s"] = (log_time_of(entries[-1]) - start) / 1e9
    return {k: v for k, v in t.items() if not k.startswith("push_")}


def run(mode: str, steps: int, pause_s: float, seed: int) -> dict:
    from live_client import LiveClient

    with tempfile.TemporaryDirectory() as tmp:
        wd = Path(tmp) / "run"
        key = Path(tmp) / "rig.key"
        generate_key(key)
        session = None
        client = None
        with start_in_thread("paper-hover-tracking", key, port=0, speed=1000.0,
                             export_dir=Path(tmp) / "export", seed=seed) as rig:
            listener = None
            if mode != "baseline":
                session = open_session("0", timeline=True)
                session.observe_rig(rig.server.rig)
                listener = session.journal_listener(wd)
                if mode == "stalled client":
                    client = LiveClient(session.url, pause_s=pause_s)
                    client.__enter__()
                    client.wait_for(lambda r: r.channels, 30)
            t0 = time.monotonic()
            settings = LoopSettings(rig=rig.rig_address, key=str(key), mode="tracking",
                                    limit=0.3, workdir=str(wd), ident_points=6, steps=steps,
                                    auto_approve=True, revs=32, seed=seed,
                                    update_tmatrix=False, thrust_compensation=True)
            run_loop(settings, on_journal=listener)
            wall = time.monotonic() - t0
        out = {"mode": mode, "wall_s": wall, **_phases(wd)}
        if session is not None:
            s = session.close()
            out.update(published=s.published, dropped=s.dropped, faults=s.faults,
                       timeline_messages=sum(s.messages.values()))
        if client is not None:
            client.__exit__(None, None, None)
            out["client_received"] = len(client.received.raw)
        return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--pause", type=float, default=10.0, help="client pause, s")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    rows = [run(m, a.steps, a.pause, a.seed) for m in ("baseline", "live, no client",
                                                       "stalled client")]
    base = rows[0]
    for r in rows:
        r["ratio_total"] = r["total_s"] / base["total_s"]
        r["ratio_steps"] = (sum(v for k, v in r.items() if k.startswith("step_") and k.endswith("_s"))
                            / max(sum(v for k, v in base.items()
                                      if k.startswith("step_") and k.endswith("_s")), 1e-9))
    if a.json:
        print(json.dumps(rows, indent=1))
        return
    for r in rows:
        steps = "  ".join(f"{k} {v:.2f}" for k, v in r.items() if k.startswith("step_") and k.endswith("_s"))
        extra = (f"  published {r['published']} dropped {r['dropped']} received {r.get('client_received', '-')}"
                 if "published" in r else "")
        print(f"{r['mode']:16s} total {r['total_s']:6.2f} s (x{r['ratio_total']:.2f})  "
              f"ident {r.get('identification_s', float('nan')):.2f}  {steps}  steps x{r['ratio_steps']:.2f}{extra}")


if __name__ == "__main__":
    main()
