"""Reading records: ``hil record summary FILE`` and ``hil record plot FILE --out PNG``."""
from __future__ import annotations

import json
import math
from pathlib import Path

import h5py
import numpy as np

from gateway.safety import FAULT_BITS, FAULT_KINDS


def open_record(path: str | Path) -> h5py.File:
    """Open a record for reading, also one left by a gateway that was killed (SWMR)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"record {p} does not exist")
    try:
        return h5py.File(p, "r")
    except OSError:
        return h5py.File(p, "r", swmr=True)   # still open for writing, or its writer was killed


def load(path: str | Path) -> dict:
    with open_record(path) as f:
        g, tg = f["samples"], f["timing"]
        out = {
            "attrs": {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()},
            "signal_names": json.loads(g["signals"].attrs["names"]),
            "signal_units": json.loads(g["signals"].attrs["units"]),
            "output_names": json.loads(g["applied"].attrs["names"]),
            "events": [{"k": int(e["k"]), "kind": e["kind"].decode(), "detail": e["detail"].decode(), "latched": bool(e["latched"])}
                       for e in f["events"][:]],
        }
        for key in ("k", "t_s", "signals", "requested", "applied", "faults", "clipped", "missed"):
            out[key] = g[key][:]
        bits = g["faults"].attrs.get("bits")
        # which bit is which fault kind, as the writing gateway had them (records before: the built-in six)
        out["fault_bits"] = json.loads(bits) if bits is not None else {k: FAULT_BITS[k] for k in FAULT_KINDS}
        for key in ("wall_s", "late_us", "turnaround_us", "overrun", "late_inputs"):
            out[key] = tg[key][:] if key in tg else np.zeros(len(out["k"]), np.uint8)
        # the controller's trace (records before it have none)
        names = [n.decode() for n in f["controller/names"][:]] if "controller" in f else []
        used = [i for i, n in enumerate(names) if n]
        out["trace_names"] = [names[i] for i in used]
        out["trace"] = f["controller/trace"][:, used] if used else np.zeros((len(out["k"]), 0))
    return out


def parts(path: str | Path) -> list[Path]:
    """The files of a record: ``path`` itself, or the parts of a rotating one, from
    ``<stem>-0000<suffix>`` along each part's ``next_part`` (so an older run's parts that the
    same name left behind are not taken for this one's); [] when there is neither."""
    p = Path(path)
    if p.exists():
        return [p]
    out, q = [], p.with_name(f"{p.stem}-0000{p.suffix}")
    while q.exists() and q not in out:
        out.append(q)
        with open_record(q) as f:
            nxt = f.attrs.get("next_part")
        if nxt is None:
            break
        q = q.with_name(nxt if isinstance(nxt, str) else nxt.decode())
    return out


def load_parts(path: str | Path) -> dict:
    """:func:`load` of every file of a record (:func:`parts`), the rows and events concatenated
    in order, and ``parts`` (how many)."""
    files = parts(path)
    if not files:
        raise FileNotFoundError(f"no record {path} and no parts of one ({Path(path).stem}-NNNN{Path(path).suffix})")
    got = [load(f) for f in files]
    out = dict(got[0])
    for key, v in got[0].items():
        if isinstance(v, np.ndarray):
            out[key] = np.concatenate([g[key] for g in got])
    out["events"] = [e for g in got for e in g["events"]]
    out["parts"] = len(files)
    return out


def integrity(path: str | Path) -> list[str]:
    """What is wrong with a record, in words (empty: nothing): datasets of unequal length, sample
    numbers that do not increase, events without a kind, a file its gateway did not close (killed,
    or its disk filled), samples served and not recorded."""
    problems = []
    with open_record(path) as f:
        lengths = {}
        for grp in ("samples", "timing", "controller"):
            if grp in f:
                for name, d in f[grp].items():
                    if name != "names":
                        lengths[f"{grp}/{name}"] = d.shape[0]
        if len(set(lengths.values())) > 1:
            problems.append("datasets of unequal length: " + ", ".join(f"{k} {v}" for k, v in sorted(lengths.items())))
        k = f["samples/k"][:]
        if len(k) > 1 and np.any(np.diff(k) <= 0):
            i = int(np.argmax(np.diff(k) <= 0))
            problems.append(f"sample numbers do not increase at row {i + 1} ({int(k[i])} then {int(k[i + 1])})")
        ev = f["events"][:]
        if len(ev) and np.any(ev["kind"] == b""):
            problems.append(f"{int(np.sum(ev['kind'] == b''))} event(s) without a kind")
        closed, served = f.attrs.get("closed_rows"), f.attrs.get("served_rows")
        stopped = f.attrs.get("stopped")
        ended, events_lost = f.attrs.get("ended"), f.attrs.get("events_lost")
        if ended is not None:
            problems.append(f"{ended if isinstance(ended, str) else ended.decode()}: its writer closed it, every row "
                            "the loop had appended in it")
        if events_lost:
            problems.append(f"{int(events_lost)} event(s) lost (the writer fell a ring of events behind)")
        if stopped is not None:
            problems.append(f"recording stopped early: {stopped}; the record holds {len(k)} rows, what was served "
                            "after is not in it (the gateway's summary counts it)")
        elif closed is None and "integrity_marks" in f.attrs:      # (records before it carry no marks)
            problems.append(f"the gateway did not close the record (killed, or a write failed): it is readable "
                            f"up to row {len(k)}, what was served after is not in it")
        elif served is not None and int(served) != int(closed):
            problems.append(f"{int(served) - int(closed)} sample(s) served were not recorded (the writer fell behind)")
    return problems


def summary(path: str | Path) -> dict:
    r = load(path)
    n = len(r["k"])
    attrs = r["attrs"]
    rig = json.loads(attrs.get("rig", "{}")) if isinstance(attrs.get("rig"), str) else {}
    sig = r["signals"]
    stats = {}
    for j, name in enumerate(r["signal_names"]):
        col = sig[:, j] if n else np.zeros(0)
        stats[name] = {"unit": r["signal_units"][j], "min": _f(col.min()) if n else None,
                       "max": _f(col.max()) if n else None, "last": _f(col[-1]) if n else None}
    outs = {}
    for j, name in enumerate(r["output_names"]):
        a = r["applied"][:, j] if n else np.zeros(0)
        outs[name] = {"min_V": _f(a.min()) if n else None, "max_V": _f(a.max()) if n else None,
                      "clipped_samples": int(np.count_nonzero(r["clipped"] & (1 << j))) if n else 0}
    faults_seen = sorted(k for k, b in r["fault_bits"].items() if n and np.any(r["faults"] & b))
    late = r["late_us"]
    turn = r["turnaround_us"][np.isfinite(r["turnaround_us"])]
    gaps = int(np.sum(np.diff(r["k"]) - 1)) if n > 1 else 0
    return {
        "file": str(path),
        "rig": rig.get("rig", {}).get("name") if rig else None,
        "mode": attrs.get("mode"),
        "software_version": attrs.get("software_version"),
        "created": attrs.get("created"),
        "samples": n,
        "first_k": int(r["k"][0]) if n else None,
        "last_k": int(r["k"][-1]) if n else None,
        # at their resolution: sample times to 1 us (k*T in floating point read 5.9990000000000006 s)
        "duration_s": _f(r["t_s"][-1] - r["t_s"][0], 6) if n else 0.0,
        "wall_s": _f(r["wall_s"][-1], 3) if n else 0.0,
        "wall_span_s": _f(r["wall_s"][-1] - r["wall_s"][0], 3) if n else 0.0,   # first to last sample
        "skipped_samples": gaps,
        "missed_commands": int(r["missed"].sum()) if n else 0,
        "samples_with_late_inputs": int(np.count_nonzero(r["late_inputs"])) if n else 0,
        "signals": stats,
        "outputs": outs,
        "faults_seen": faults_seen,
        "events": len(r["events"]),
        "event_kinds": sorted({e["kind"] for e in r["events"]}),
        "integrity": integrity(path),
        "timing": {"p50_late_us": _pct(late, 50), "p99_late_us": _pct(late, 99), "max_late_us": _f(late.max()) if n else None,
                   "p50_turnaround_us": _pct(turn, 50), "p99_turnaround_us": _pct(turn, 99)},
    }


def _f(x, digits: int | None = None) -> float:
    x = float(x)
    if not math.isfinite(x):
        return None
    return x if digits is None else round(x, digits)


def _pct(a, p):
    return round(float(np.percentile(a, p)), 2) if len(a) else None


def plot(path: str | Path, out: str | Path) -> Path:
    """Inputs (grouped by unit), applied vs requested outputs, faults and timing, one PNG."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = load(path)
    t = r["t_s"]
    units, states = _signal_panels(r)
    other = _trace_panels(r, units, states)
    scaled, volts = _output_panels(r)
    plotted = [u for u in ("mm", "mm/s", "N", "mm (line)") if u in units]
    rows = len(plotted) + 2 + bool(states) + bool(other) + bool(scaled)
    fig, all_axes = plt.subplots(rows + 1, 1, figsize=(11, 2.4 * rows + 2.2), height_ratios=[1.0] * rows + [0.9])
    axes, zoom = all_axes[:-1], all_axes[-1]
    for a in axes[:-1]:
        a.sharex(axes[-1])
        a.tick_params(labelbottom=False)
    for ax, unit in zip(axes, plotted):
        _draw_lines(ax, t, units[unit], unit)
    i = len(plotted)
    if states:
        _draw_states(axes[i], t, states)
        i += 1
    if other:
        _draw_controller(axes[i], t, other)
    if scaled:
        _draw_scaled(axes[-3], t, r, scaled)
    colors = _draw_volts(axes[-2], t, r, volts)
    _draw_timing(axes, t, r)
    _draw_zoom(zoom, t, r, volts, colors)
    s = summary(path)
    fig.suptitle(f"{s['rig']} ({s['mode']}): {s['samples']} samples, {s['missed_commands']} missed commands, "
                 f"faults: {', '.join(s['faults_seen']) or 'none'}", fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _signal_panels(r: dict) -> tuple[dict, list]:
    """The record's inputs to draw: ``(unit -> [(name, column, linestyle)], [(name, column, unit)] of states)``."""
    t = r["t_s"]
    units: dict = {}
    states = []                                        # bits and program states: a step panel
    for j, (name, unit) in enumerate(zip(r["signal_names"], r["signal_units"])):
        col = r["signals"][:, j]
        if len(t) and not np.any(np.isfinite(col) & (col != 0)):
            continue                                   # an input that never read anything (absent: NaN, or all 0)
        if unit == "0/1" or name.endswith("_program_state"):
            states.append((name, r["signals"][:, j], unit))
        elif name.endswith("_width_mm"):
            units.setdefault("mm (line)", []).append((name, r["signals"][:, j], "-"))
        elif unit in ("mm", "mm/s", "N") and not name.endswith("_s_mm"):
            units.setdefault(unit, []).append((name, r["signals"][:, j], "-"))
    return units, states


def _trace_panels(r: dict, units: dict, states: list) -> list:
    """Add the controller's trace to ``units`` and ``states`` by its names' units; the rest, ``[(label, column)]``."""
    other = []                                         # the controller's trace, by its names' units
    for j, name in enumerate(r["trace_names"]):
        col = r["trace"][:, j]
        if not np.any(np.isfinite(col)):
            continue
        label = f"{name} (controller)"
        if name.endswith("_N"):
            units.setdefault("N", []).append((label, col, "--"))
        elif name.endswith("_mm_s"):
            units.setdefault("mm/s", []).append((label, col, "--"))
        elif name.endswith("_mode"):
            states.append((label, col, "0/1"))
        else:
            other.append((label, col))
    return other


def _output_panels(r: dict) -> tuple[list, list]:
    """The outputs with an engineering scale ``[(j, name, per_V, unit)]`` and those drawn in volts ``[(j, name)]``."""
    # outputs with an engineering scale (a spindle drive's rpm, a Z stage's mm: the dac driver's
    # per_V) are drawn in their units, on a panel of their own: beside the feed drives' +-10 V they
    # would be flat lines
    try:
        drivers = json.loads(r["attrs"].get("rig", "{}")).get("drivers", {})
    except (TypeError, ValueError):
        drivers = {}
    scaled = [(j, name, drivers[name]["per_V"], drivers[name]["per_V_unit"]) for j, name in enumerate(r["output_names"])
              if isinstance(drivers.get(name), dict) and drivers[name].get("per_V")]
    volts = [(j, name) for j, name in enumerate(r["output_names"]) if j not in {sj for sj, *_ in scaled}]
    return scaled, volts


def _draw_lines(ax, t, lines: list, unit: str) -> None:
    """One panel of ``(name, column, linestyle)`` lines against ``t`` (s), labelled ``unit``."""
    for name, col, ls in lines:
        ax.plot(t, col, lw=1, ls=ls, label=name)
    ax.set_ylabel(unit)
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)


def _draw_states(ax, t, states: list) -> None:
    """The step panel of bits and program states, each 0/1 one 1.2 above the one before."""
    for n, (name, col, unit) in enumerate(states):
        ax.step(t, col + 1.2 * n * (unit == "0/1"), where="post", lw=1, label=name)
    ax.set_ylabel("state")
    ax.legend(loc="upper right", fontsize=8, ncol=2)
    ax.grid(alpha=0.3)


def _draw_controller(ax, t, other: list) -> None:
    """The panel of the controller's trace values with no unit of a panel of their own."""
    for name, col in other:
        ax.plot(t, col, lw=0.8, label=name)
    ax.set_ylabel("controller")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)


def _draw_scaled(ax, t, r: dict, scaled: list) -> None:
    """The panel of the scaled outputs, applied and requested, in their units (rpm as krpm)."""
    for j, name, per_V, unit in scaled:
        f, shown = (per_V / 1000.0, "krpm") if unit == "rpm" else (per_V, unit)
        ax.plot(t, r["applied"][:, j] * f, lw=1, label=f"{name} applied ({shown})")
        ax.plot(t, r["requested"][:, j] * f, lw=0.8, ls="--", label=f"{name} requested ({shown})")
    ax.set_ylabel(" / ".join(dict.fromkeys("krpm" if u == "rpm" else u for *_, u in scaled)))
    ax.legend(loc="upper right", fontsize=8, ncol=2)
    ax.grid(alpha=0.3)


#: the zoomed panel of the outputs: this long a window (s) at the middle of the record
INSET_S = 0.05


def _step_rms(col: np.ndarray) -> float | None:
    """The RMS of a command's step between consecutive samples (V), over its finite samples."""
    d = np.diff(col)
    d = d[np.isfinite(d)]
    return float(np.sqrt(np.mean(d * d))) if len(d) else None


def _draw_volts(ax, t, r: dict, volts: list) -> list:
    """The panel of the outputs in volts, applied and requested (V), each labelled with the RMS of
    its step between samples; returns each output's colour."""
    colors = []
    for j, name in volts:
        rms = _step_rms(r["applied"][:, j])
        extra = f", step RMS {rms:.3g} V" if rms is not None else ""
        line, = ax.plot(t, r["applied"][:, j], lw=1, label=f"{name} applied{extra}")
        colors.append(line.get_color())
        ax.plot(t, r["requested"][:, j], lw=0.8, ls="--", color=line.get_color(), alpha=0.6, label=f"{name} requested")
    ax.set_ylabel("output (V)")
    ax.legend(loc="upper right", fontsize=8, ncol=2)
    ax.grid(alpha=0.3)
    return colors


def _draw_zoom(ax, t, r: dict, volts: list, colors: list) -> None:
    """The bottom panel: the applied outputs over ``INSET_S`` at the middle of the record, sample by
    sample, each about its own mean (so that outputs volts apart share one scale): chatter at the
    sampling rate is visible here, or visibly absent."""
    if len(t) < 2 or not volts:
        ax.set_visible(False)
        return
    mid = 0.5 * (t[0] + t[-1])
    w = (t >= mid - INSET_S / 2) & (t <= mid + INSET_S / 2)
    for (j, name), c in zip(volts, colors):
        col = r["applied"][w, j]
        mean = float(np.nanmean(col)) if np.any(np.isfinite(col)) else 0.0
        ax.plot((t[w] - mid) * 1e3, col - mean, lw=0.8, marker=".", ms=3, color=c, label=f"{name} (mean {mean:.3g} V)")
    ax.set_xlabel(f"t - {mid:.3f} s (ms): {INSET_S * 1e3:.0f} ms at the middle of the record, every sample")
    ax.set_ylabel("output - mean (V)")
    ax.legend(loc="upper right", fontsize=8, ncol=len(volts))
    ax.grid(alpha=0.3)


def _draw_timing(axes, t, r: dict) -> None:
    """The last panel: SYNC lateness and turnaround (us); each latched fault a red line across every panel."""
    ax = axes[-1]
    if r["attrs"].get("mode") == "realtime":
        ax.plot(t, r["late_us"], lw=0.6, label="SYNC lateness (us)")
    ax.plot(t, r["turnaround_us"], lw=0.6, label="controller turnaround (us)")
    ax.set_ylabel("us")
    for e in r["events"]:
        if e["latched"]:
            tk = e["k"] * (t[1] - t[0] if len(t) > 1 else 1e-3)
            for a in axes:
                a.axvline(tk, color="red", lw=0.8, alpha=0.6)
            axes[0].annotate(e["kind"], (tk, 1.0), xycoords=("data", "axes fraction"), color="red", fontsize=8, rotation=90, va="top")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_xlabel("t (s)")
