"""``hil bench gains``: the cached gain table against the exact DARE gain, and what each costs."""
from __future__ import annotations

import time

from controllers.contour import PAPER1
from controllers.errorspace import AxisModel, Weights, bottom_level, exact_gain
from controllers.gains import GainTable, accuracy

from .paper1.run import CASES, FREEFORM_CASES
from .registry import Experiment, experiment


def bench_gains(points: int = 300) -> dict:
    x = AxisModel(PAPER1["tau_x_s"], PAPER1["K_x"])
    y = AxisModel(PAPER1["tau_y_s"], PAPER1["K_y"])
    A, B = bottom_level(x, y)
    per_case = {}
    worst = 0.0
    for c in FREEFORM_CASES:
        q, qb = CASES[c]
        w = Weights(q, qb)
        t = GainTable.cached(x, y, w)
        acc = accuracy(t, x, y, w, points, seed=1)
        per_case[c] = {"q": q, "q_b": qb, **acc}
        worst = max(worst, acc["max_rel_err"])
    t = GainTable.cached(x, y, Weights(0.1, 1e-3))
    n = 20000
    t0 = time.perf_counter()
    for i in range(n):
        t.lookup(-1.5 + 3.0 * (i % 97) / 96, 1.5 - 3.0 * (i % 89) / 88)
    us_lookup = (time.perf_counter() - t0) / n * 1e6
    m = 200
    t0 = time.perf_counter()
    for i in range(m):
        exact_gain(A, B, Weights(0.1, 1e-3), -1.5 + 3.0 * i / m, 0.3)
    us_dare = (time.perf_counter() - t0) / m * 1e6
    return {"max_rel_err": worst, "us_per_lookup": round(us_lookup, 2), "us_per_dare": round(us_dare, 1),
            "grid": t.n, "range": [-1.5, 1.5], "interpolation": "bicubic (Catmull-Rom)", "cases": per_case,
            "aim_max_rel_err": 1e-3, "aim_us_per_lookup": 10.0}


@experiment
class BenchGains(Experiment):
    """The gain table against the exact DARE: accuracy and cost per lookup (JSON)"""

    verb, name = "bench", "gains"

    def add_arguments(self, p):
        p.add_argument("--json", action="store_true")

    def main(self, args) -> int:
        import json
        res = bench_gains()
        print(json.dumps(res, indent=2) if args.json else " ".join(f"{k}={v}" for k, v in res.items()))
        return 0
