"""``hil bench codec``: the cost of the wire per sample.

For one CNC sample (SYNC, CNC_DAC, CNC_ENCODER, DYNAMOMETER, one NODE_STATUS: the worst sample)
and one FEF sample (SYNC, RAM_DAC, RAM_ENCODER, LOAD_CELL, PMAC_FEED, one NODE_STATUS) every frame
is encoded once and decoded once, as the gateway and the nodes do between them. Timed per sample
with ``perf_counter_ns``; the median over ``samples`` repetitions is reported, next to the same work
done with cantools' own ``encode``/``decode`` (the ratio is what to compare: this machine is noisy).
"""
from __future__ import annotations

import statistics
import time

from drivers.schema import Schema, load_schema

CNC_FRAMES = {
    "SYNC": (7,),
    "CNC_DAC": (1.25, -3.5),
    "CNC_ENCODER": (123456, -98765),
    "DYNAMOMETER": (12.5, -8.25, 3.0),
    "NODE_STATUS_CNC_ENC": (1, 2, 0, 7),
}
FEF_FRAMES = {
    "SYNC": (7,),
    "RAM_DAC": (2.5,),
    "RAM_ENCODER": (4567890,),
    "LOAD_CELL": (27,),
    "PMAC_FEED": (2731, 41, 1, 1),
    "NODE_STATUS_FEF_LC": (4, 2, 0, 7),
}


def _time_fast(schema: Schema, frames: dict, samples: int) -> list[float]:
    codecs = [(schema.message(n), v) for n, v in frames.items()]
    out = []
    ns = time.perf_counter_ns
    for _ in range(samples):
        t0 = ns()
        for codec, values in codecs:
            data = codec.encode(values)
            codec.decode(data)
        out.append((ns() - t0) / 1000.0)
    return out


def _time_cantools(schema: Schema, frames: dict, samples: int) -> list[float]:
    msgs = []
    for n, v in frames.items():
        m = schema.db.get_message_by_name(n)
        msgs.append((m, dict(zip((s.name for s in m.signals), v))))
    out = []
    ns = time.perf_counter_ns
    for _ in range(samples):
        t0 = ns()
        for m, values in msgs:
            data = m.encode(values)
            m.decode(data)
        out.append((ns() - t0) / 1000.0)
    return out


def bench_codec(samples: int = 5000) -> dict:
    schema = load_schema()
    for frames in (CNC_FRAMES, FEF_FRAMES):  # warm-up, and check both paths agree
        _time_fast(schema, frames, 200)
        _time_cantools(schema, frames, 50)
        for n, v in frames.items():
            m = schema.message(n)
            ref = bytes(schema.db.get_message_by_name(n).encode(dict(zip(m.signal_names, v))))
            if m.encode(v) != ref:
                raise AssertionError(f"fast codec and cantools disagree on {n}: {m.encode(v).hex()} != {ref.hex()}")
    cnc = _time_fast(schema, CNC_FRAMES, samples)
    fef = _time_fast(schema, FEF_FRAMES, samples)
    ref_n = max(500, samples // 5)
    cnc_ct = _time_cantools(schema, CNC_FRAMES, ref_n)
    fef_ct = _time_cantools(schema, FEF_FRAMES, ref_n)
    med = statistics.median
    q = lambda xs, p: sorted(xs)[int(p * (len(xs) - 1))]  # noqa: E731
    res = {
        "us_per_sample": round(max(med(cnc), med(fef)), 3),
        "us_per_sample_cnc": round(med(cnc), 3),
        "us_per_sample_fef": round(med(fef), 3),
        "p99_us_per_sample_cnc": round(q(cnc, 0.99), 3),
        "p99_us_per_sample_fef": round(q(fef, 0.99), 3),
        "cantools_us_per_sample_cnc": round(med(cnc_ct), 3),
        "cantools_us_per_sample_fef": round(med(fef_ct), 3),
        "speedup_vs_cantools": round((med(cnc_ct) + med(fef_ct)) / (med(cnc) + med(fef)), 2),
        "frames_cnc": list(CNC_FRAMES),
        "frames_fef": list(FEF_FRAMES),
        "samples": samples,
        "aim_us_per_sample": 20.0,
    }
    res["meets_aim"] = res["us_per_sample"] < res["aim_us_per_sample"]
    return res
