"""Paper II's force model identified through the gateway: ``hil identify milling`` (eq. 18).

For each (spindle speed, depth of cut) of a grid, one run through the gateway:
x is driven open loop along a straight slot, one constant voltage per feed per tooth
(``f_t = V / (N_s N_f)``, :data:`IDENT_GAIN_MM_S_PER_V`), the virtual dynamometer measures. Per segment, after
``SEGMENT_SKIP_S`` of transient: the measured feed (encoder positions) and ``F_n^max``, the
largest lateral force ``|(f_x, f_y)|`` over each trailing spindle revolution, averaged over the
segment. The dynamometer samples at 1 kHz, a few samples per tooth pass: a revolution's largest
*sample* is below the continuous peak (by ~0.5 % on the Paper II cut, measured on the virtual
model), and the same estimator is used for the model and for the metrics
(:mod:`experiments.paper2.forces`), so what the model predicts is what the metrics read. Eq. (18)
is fitted to all points (:func:`controllers.forcemodel.fit`). Each run commands its spindle speed
and depth of cut over the wire where the rig has the ``CNC_SPINDLE`` outputs (a constant
``u_spindle`` and ``u_z`` column of the playback), and the virtual rig starts in the cut at them
(``--set devices.milling.*``). Identification stays on a virtual rig: on a machine each run would
need its own fresh slot in the stock.
"""
from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from controllers.forcemodel import fit, model_path
from gateway.config import load_rig
from hilconf.arguments import RUN, add, rig
from hiltools import launch
from hiltools.records import load

from ..cluster import fan_out
from ..registry import Experiment, experiment
from .forces import lateral_force, need_milling_rig, per_rev_max, rev_samples

#: Spindle speeds whose tooth period is not a whole number of samples: at 5000 rpm (4 flutes: 3.000
#: ms) the 1 kHz dynamometer sees only 3 phases of each tooth pass, and the per-revolution maximum
#: reads up to 2.5 % low (measured); 5500 rpm (2.727 ms) sweeps the phases.
IDENT_SPINDLES_RPM = (5500.0, 6500.0, 7000.0, 8000.0)
IDENT_DEPTHS_MM = (0.3, 0.4, 0.5, 0.6)
IDENT_FEEDS_PER_TOOTH_MM = (0.002, 0.004, 0.006, 0.008)
#: The identification runs are open loop (``hil control playback``): one constant voltage per feed,
#: ``(feed + IDENT_FRICTION_MM_S) / IDENT_GAIN_MM_S_PER_V`` (Paper II's nominal x drive), and the feed
#: that results is measured. Closed loop, the error-space law chatters at the Nyquist rate on the
#: encoder's quantisation (its model inverse has a pole at the ZOH zero, z ~ -0.97): ~2-4 V RMS,
#: +-10 % of the feed, +-20 % of the chip load, and the fit would model the chatter.
IDENT_GAIN_MM_S_PER_V = 1.88
IDENT_FRICTION_MM_S = 0.12
SEGMENT_S = 0.45
SEGMENT_SKIP_S = 0.15


# ------------------------------------------------------------------------------ identification
def identify(rig_arg: str, overrides: list[str], spindles=IDENT_SPINDLES_RPM, depths=IDENT_DEPTHS_MM,
             feeds_per_tooth=IDENT_FEEDS_PER_TOOTH_MM, mode: str = "lockstep", out: str | None = None,
             progress: bool = True, workers: int = 2) -> dict:
    """Eq. (18) identified on ``rig_arg``: one open-loop run per (spindle, depth), ``workers`` at a
    time, each on its own private bus; the model is saved (``out``, or the rig's cache entry) and
    the points, the fit and its errors returned."""

    base = load_rig(rig_arg, overrides)
    rig = base
    dyn = need_milling_rig(rig, "hil identify milling")
    if not launch.is_virtual(rig):
        raise ValueError(f"rig {rig.name} is not virtual: each identification run slots the stock open loop from a "
                         f"start in the cut, which a machine cannot do from here; identify on the virtual twin, or fit "
                         f"points measured on the machine with controllers.forcemodel.fit")
    _check_ident_grid(spindles, depths, feeds_per_tooth)
    outs = [sp.name for sp in rig.drivers.specs if sp.kind == "dac"]       # the gateway's output order
    per_V = {sp.name: sp.config.per_V for sp in rig.drivers.specs if sp.kind == "dac"}
    flutes = int(rig.data.get("devices", {}).get("milling", {}).get("flutes", 4))
    T = rig.sample_period_s
    runs = [(j, N, d) for j, (N, d) in enumerate((N, d) for N in spindles for d in depths)]
    points = []
    with tempfile.TemporaryDirectory(prefix="hil-millid-") as tmp:
        def one(job: tuple) -> list[dict]:
            """One run on its own private bus and endpoints (runs go ``workers`` at a time)."""
            j, N, d = job
            rig_j, over_j = launch.load_private(rig_arg, overrides, f"millid-{j}")
            feeds = [ft * N * flutes / 60.0 for ft in feeds_per_tooth]
            volts = Path(tmp) / f"steps-{j}.csv"
            n_seg = int(round(SEGMENT_S / T))
            seq = _ident_volts(feeds, n_seg, outs, per_V, N, d)
            np.savetxt(volts, seq, delimiter=",")
            record = f"{tmp}/run-{j}.h5"
            ov = over_j + [f"devices.milling.spindle_rpm={N}", f"devices.milling.depth_of_cut_mm={d}"]
            launch.run_session(rig_j, rig_arg, ov, mode, record, len(seq) * T + 0.05, "playback", [f'file="{volts}"'],
                               start_devices=True)
            return _segment_points(load(record), N, d, T, dyn, feeds, feeds_per_tooth, n_seg)

        for pts in fan_out(one, runs, workers, "identify milling", progress):   # in run order: the fit does not depend on timing
            points.extend(pts)
    model = _fit_points(points)
    target = Path(out) if out else model_path(base.name)
    model.save(target)
    return _ident_result(base.name, target, model, points)


def _check_ident_grid(spindles, depths, feeds_per_tooth) -> None:
    """Refuse a grid eq. (18) cannot be fitted to: too few distinct values, or one out of range (rpm, mm, mm)."""
    for what, vals, lo, hi in (("spindle speed", spindles, 100.0, 200_000.0), ("depth of cut", depths, 1e-3, 20.0),
                               ("feed per tooth", feeds_per_tooth, 1e-5, 1.0)):
        if len(set(vals)) < (3 if what != "feed per tooth" else 2):
            raise ValueError(f"{what}: {len(set(vals))} distinct values; eq. (18) needs at least "
                             f"{3 if what != 'feed per tooth' else 2}")
        bad = [v for v in vals if not lo <= v <= hi]
        if bad:
            raise ValueError(f"{what} {bad[0]:g} is outside [{lo:g}, {hi:g}]")


def _ident_volts(feeds: list[float], n_seg: int, outs: list[str], per_V: dict, N: float, d: float) -> np.ndarray:
    """One run's playback (samples x outputs, V): ``n_seg`` samples per feed (mm/s) on x, open loop, and
    the spindle (rpm) and depth (mm) held where the rig has those outputs."""
    seq = np.zeros((n_seg * len(feeds), len(outs)))
    for s, v in enumerate(feeds):          # x only, open loop: the nominal volts for the feed
        seq[s * n_seg:(s + 1) * n_seg, outs.index("u_x")] = (v + IDENT_FRICTION_MM_S) / IDENT_GAIN_MM_S_PER_V
    for name, value in (("u_spindle", N), ("u_z", -d)):     # the spindle and the depth over the wire, where it has them
        if name in outs:
            seq[:, outs.index(name)] = value / per_V[name]
    return seq


def _segment_points(r: dict, N: float, d: float, T: float, dyn: str, feeds: list[float], feeds_per_tooth,
                    n_seg: int) -> list[dict]:
    """One run's record ``r`` as points: per feed segment the measured feed (mm/s, a line through x) and
    the mean and std of the per-revolution largest lateral force (N) after ``SEGMENT_SKIP_S``."""
    faults = sorted({e["kind"] for e in r["events"] if e["latched"]})
    if faults:
        raise RuntimeError(f"identification run at {N:g} rpm, {d:g} mm latched {', '.join(faults)}")
    commanded = np.nonzero(np.all(np.isfinite(r["requested"]), axis=1))[0]
    i0 = int(commanded[0]) if len(commanded) else 0
    k = r["k"][i0:] - r["k"][i0]
    F = per_rev_max(lateral_force(r, dyn)[i0:], rev_samples(N, T))
    x = r["signals"][i0:, r["signal_names"].index("x_mm")]
    pts = []
    for s, v in enumerate(feeds):
        idx = np.nonzero((k >= s * n_seg + int(SEGMENT_SKIP_S / T)) & (k < (s + 1) * n_seg))[0]
        if len(idx) < 20:
            raise RuntimeError(f"segment {s} at {N:g} rpm, {d:g} mm has {len(idx)} steady samples")
        v_meas = float(np.polyfit(k[idx] * T, x[idx], 1)[0])
        pts.append({"spindle_rpm": N, "depth_mm": d, "feed_per_tooth_mm": feeds_per_tooth[s],
                    "target_feed_mm_s": round(v, 6), "measured_feed_mm_s": round(v_meas, 6),
                    "force_N": round(float(F[idx].mean()), 5), "force_std_N": round(float(F[idx].std()), 5)})
    return pts


def _fit_points(points: list[dict]):
    """Eq. (18) fitted to ``points``; each point gets the model's force (N) and its error (%)."""
    P = {k: np.array([p[k] for p in points]) for k in ("measured_feed_mm_s", "spindle_rpm", "depth_mm", "force_N")}
    model = fit(P["measured_feed_mm_s"] * 60.0, P["spindle_rpm"], P["depth_mm"], P["force_N"])
    pred = model.force_N(P["measured_feed_mm_s"] * 60.0, P["spindle_rpm"], P["depth_mm"])
    for p, f in zip(points, pred):
        p["model_N"] = round(float(f), 5)
        p["error_pct"] = round(float(100.0 * (f / p["force_N"] - 1.0)), 4)
    return model


def _ident_result(rig_name: str, target: Path, model, points: list[dict]) -> dict:
    """What ``hil identify milling`` returns: the model's file, fit errors (%), parameters, ranges, the points."""
    res = {"rig": rig_name, "model": target.as_posix(), "rms_pct": round(model.rms_pct, 4),
           "max_abs_error_pct": round(max(abs(p["error_pct"]) for p in points), 4), "points": points,
           "parameters": {k: v for k, v in model.to_json().items() if k in ("K1", "b1", "kc1", "kc2", "kc3", "kd1", "kd2", "kd3")},
           "ranges": {"feed_mm_min": model.feed_mm_min, "spindle_rpm": model.spindle_rpm, "depth_mm": model.depth_mm},
           "paper2_rms_pct": 0.26}
    if 7000.0 >= model.spindle_rpm[0] and 7000.0 <= model.spindle_rpm[1] and model.depth_mm[0] <= 0.5 <= model.depth_mm[1]:
        res["feed_for_30N_at_7000rpm_0.5mm_mm_s"] = round(model.feed_for(30.0, 7000.0, 0.5) / 60.0, 5)
    return res


# ------------------------------------------------------------------------------ hil identify milling
def _floats(text: str) -> tuple[float, ...]:
    import argparse
    try:
        vals = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected numbers separated by commas") from None
    if not vals:
        raise argparse.ArgumentTypeError("expected at least one number")
    return vals


@experiment
class IdentifyMilling(Experiment):
    """Paper II's force model, eq. (18), from open-loop cuts on a virtual milling rig through the gateway"""

    verb, name = "identify", "milling"

    def add_arguments(self, p):
        add(p, rig("cnc-milling-virtual"), RUN[0])
        p.add_argument("--spindles", type=_floats, default=IDENT_SPINDLES_RPM, metavar="RPM,...",
                       help="spindle speeds (default 5500,6500,7000,8000)")
        p.add_argument("--depths", type=_floats, default=IDENT_DEPTHS_MM, metavar="MM,...",
                       help="depths of cut (default 0.3,0.4,0.5,0.6)")
        p.add_argument("--feeds-per-tooth", type=_floats, default=IDENT_FEEDS_PER_TOOTH_MM, metavar="MM,...",
                       help="feeds per tooth (default 0.002,0.004,0.006,0.008)")
        p.add_argument("--out", default=None, metavar="JSON", help="write the model here (default: the rig's, in the cache)")
        p.add_argument("--workers", type=int, default=2, help="runs at a time, each on its own bus (default 2)")
        p.add_argument("--json", action="store_true")

    def main(self, args) -> int:
        try:
            res = identify(args.rig, args.overrides, args.spindles, args.depths, args.feeds_per_tooth, args.mode, args.out,
                           workers=args.workers)
        except RuntimeError as exc:
            print(f"hil identify milling: error: {exc}", file=sys.stderr)
            return 1
        if args.json:
            print(json.dumps(res, indent=2))
            return 0
        p = res["parameters"]
        print(f"F_n^max = {p['K1']:.5g} V^{p['b1']:.4f} (n^{p['kc1']:.4f} (n^2 {p['kc2']:+.4g} n {p['kc3']:+.4g})) "
              f"(d^{p['kd1']:.4f} (d^2 {p['kd2']:+.4g} d {p['kd3']:+.4g}))  [N; V mm/min, n 1000 rpm, d mm]")
        print(f"  {len(res['points'])} points, RMS error {res['rms_pct']:.3f} % (Paper II: 0.26 %), "
              f"worst {res['max_abs_error_pct']:.3f} %")
        if "feed_for_30N_at_7000rpm_0.5mm_mm_s" in res:
            print(f"  30 N at 7000 rpm, 0.5 mm: feed {res['feed_for_30N_at_7000rpm_0.5mm_mm_s']:.4f} mm/s")
        print(f"  model written to {res['model']}")
        return 0
