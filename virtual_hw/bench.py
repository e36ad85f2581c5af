"""``hil bench plant``: the cost of one period of each virtual plant (physics + measurement frames).

Each figure is the median over ``steps`` periods of ``plant.step()`` followed by
``plant.measurements()`` (the node's whole work per SYNC, less the transport), timed per period.
The CNC is timed with both axes under friction and random voltages; with milling on it is timed
separately (``us_per_step_cnc_milling``), as milling is optional and costs a vectorised force sum.
The FEF is timed running its dash program with the paste, bubbles and bead.
"""
from __future__ import annotations

import random
import statistics
import time

from drivers.schema import load_schema

from .config import load_virtual_rig


def _time(plant, steps: int, command) -> list[float]:
    ns = time.perf_counter_ns
    out = []
    for k in range(steps):
        command(plant, k)
        t0 = ns()
        plant.step()
        plant.measurements()
        out.append((ns() - t0) / 1000.0)
    return out


def bench_plant(steps: int = 20000) -> dict:
    schema = load_schema()
    rng = random.Random(3)
    volts = [rng.uniform(-6, 6) for _ in range(256)]

    def cnc_cmd(p, k):
        if k % 50 == 0:
            p.apply_command("CNC_DAC", (volts[(k // 50) % 256], volts[(k // 50 + 7) % 256]))

    def fef_cmd(p, k):
        p.apply_command("RAM_DAC", (0.03 if p.pmac.extrude else -0.05,))

    cnc = load_virtual_rig("cnc-virtual").build(schema)
    mill = load_virtual_rig("cnc-virtual", ["devices.milling.enabled=true"]).build(schema)
    fef = load_virtual_rig("fef-virtual", ["devices.fef.bubbles.rate_per_s=0.5"]).build(schema)
    for plant, cmd in ((cnc, cnc_cmd), (mill, cnc_cmd), (fef, fef_cmd)):
        _time(plant, 500, cmd)  # warm-up
    t_cnc = _time(cnc, steps, cnc_cmd)
    t_mill = _time(mill, max(1000, steps // 4), cnc_cmd)
    t_fef = _time(fef, steps, fef_cmd)
    med = statistics.median
    p99 = lambda xs: sorted(xs)[int(0.99 * (len(xs) - 1))]  # noqa: E731
    return {
        "us_per_step_cnc": round(med(t_cnc), 3),
        "us_per_step_fef": round(med(t_fef), 3),
        "us_per_step_cnc_milling": round(med(t_mill), 3),
        "p99_us_per_step_cnc": round(p99(t_cnc), 3),
        "p99_us_per_step_fef": round(p99(t_fef), 3),
        "steps": steps,
        "aim_us_per_step_cnc": 10.0,
        "aim_us_per_step_fef": 20.0,
        "cnc_breakaways": cnc.x.breakaways + cnc.y.breakaways,
    }
