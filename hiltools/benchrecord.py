"""``hil bench recorder``: what the record's writer costs the sample loop.

A stand-in for the realtime loop (it sleeps to 200 us before each 1 ms slot and spins the rest, as
``gateway.clock`` does, and appends one row of the CNC's width a slot) runs beside a recorder
whose writer is a thread of the same process (as it was) or a process of its own (as it is),
trials alternating so both see the same host. Per trial: the loop's gaps between slots over 2
and 5 ms and the largest, and the writer's rows. Compare the two writers within one run: this
machine's own stalls come and go by the minute."""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from gateway.recorder import Recorder

#: the CNC's record width: x, y, their speeds, three forces; two outputs
SIGNALS = ["x_mm", "y_mm", "x_mm_s", "y_mm_s", "fx_N", "fy_N", "fz_N"]
OUTPUTS = ["u_x", "u_y"]


def _trial(folder: Path, writer: str, seconds: float, i: int) -> dict:
    rec = Recorder(folder / f"{writer}-{i}.h5", SIGNALS, ["mm"] * len(SIGNALS), OUTPUTS, {}, writer=writer)
    sig, u = [0.0] * len(SIGNALS), [0.0, 0.0]
    gaps = np.empty(int(seconds * 1000) + 10)
    n = 0
    t_next = last = time.perf_counter()
    end = t_next + seconds
    try:
        while last < end and n < len(gaps):
            t_next += 1e-3
            while time.perf_counter() < t_next - 200e-6:
                time.sleep(100e-6)
            while (now := time.perf_counter()) < t_next:
                pass
            if now - t_next > 0.5e-3:                    # (late by more than T/2: the slots it missed)
                t_next += (now - t_next) // 1e-3 * 1e-3
            gaps[n] = now - last
            last = now
            rec.append(n, n * 1e-3, sig, u, u, 0, 0, 0, now, 0.0, 0.0, 0)
            n += 1
    finally:
        rec.close()
    g = gaps[5:n] * 1e3
    st = rec.status()
    return {"gaps_over_2ms": int((g > 2).sum()), "gaps_over_5ms": int((g > 5).sum()),
            "max_gap_ms": round(float(g.max()), 2), "rows": st["rows"], "served": st["served"]}


def bench_recorder(trials: int = 4, seconds: float = 5.0, say=print) -> dict:
    """``trials`` pairs of ``seconds`` each (thread, then process); totals and the ratio."""
    out = {"thread": [], "process": []}
    with tempfile.TemporaryDirectory(prefix="hil-bench-recorder-") as d:
        for i in range(trials):
            for writer in ("thread", "process"):
                r = _trial(Path(d), writer, seconds, i)
                out[writer].append(r)
                say(f"  trial {i + 1}/{trials} writer {writer}: {r['gaps_over_2ms']} gaps over 2 ms, "
                    f"{r['gaps_over_5ms']} over 5 ms, largest {r['max_gap_ms']} ms")
    tot = {w: {"gaps_over_2ms": sum(r["gaps_over_2ms"] for r in rs), "gaps_over_5ms": sum(r["gaps_over_5ms"] for r in rs),
               "max_gap_ms": max(r["max_gap_ms"] for r in rs), "all_rows_recorded": all(r["rows"] == r["served"] for r in rs)}
           for w, rs in out.items()}
    return {"seconds_per_trial": seconds, "trials": out, "total": tot,
            "gaps_over_2ms_thread_per_process": round(tot["thread"]["gaps_over_2ms"] / max(tot["process"]["gaps_over_2ms"], 1), 1),
            "gaps_over_5ms_thread_per_process": round(tot["thread"]["gaps_over_5ms"] / max(tot["process"]["gaps_over_5ms"], 1), 1),
            "ok": tot["process"]["all_rows_recorded"] and tot["thread"]["all_rows_recorded"]}
