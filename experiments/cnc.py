"""What a run on the table-top CNC shares, Paper I's and Paper II's alike: the checks before it
starts (the path fits the table, the rig's G-code work offsets) and the contour-error metrics read
from its record (axis and contour errors in um, the corners' transients, the steady RMS), with the
windows they are taken over."""
from __future__ import annotations

import numpy as np

from drivers.machines import need
from hiltools.records import load

from . import smoothness

#: the windows of the metrics (s): a corner's transient from the sample the reference turns it; the
#: start of the run, and around each corner, axis reversal, start from rest or stop of the
#: reference, left out of the steady RMS
CORNER_WINDOW_S = 0.3
START_S = 0.3
BEFORE_S = 0.05
AFTER_S = 0.3
#: a change of the reference's speed within one sample larger than this share of the larger of the
#: two speeds (and than SPEED_JUMP_MIN_MM_S) is a start or a stop: a G-code program's moves start
#: from rest and stop at full feed (a dwell, a Z move, travel), at any feed
SPEED_JUMP_SHARE = 0.25
SPEED_JUMP_MIN_MM_S = 0.05


def voltage_law_argument(p, equation: str) -> None:
    """``--voltage-law`` of ``hil run contour``, ``hil run milling`` and ``hil report milling``
    (``equation``: the paper's law, "(25)" or "(36)"; checked by the controllers' settings)."""
    p.add_argument("--voltage-law", choices=("paper", "smooth"), default="paper",
                   help=f"paper: eq. {equation} as printed, the reproduction (cancels the sampling zero: the command "
                        "chatters); smooth: the zero kept, an observer on the counts (docs/paper1.md)")


def offsets_setting(offsets: dict) -> str:
    """The work offsets as a controller's ``--set`` value (an inline TOML table)."""
    return "work_offsets_mm={" + ", ".join(f"{k} = [{v[0]}, {v[1]}]" for k, v in offsets.items()) + "}"


def gcode_offsets(rig) -> dict:
    """The rig's G-code work offsets (``[gcode] work_offsets_mm = { G54 = [x, y], ... }``), checked."""
    table = rig.data.get("gcode", {})
    bad = set(table) - {"work_offsets_mm"}
    if bad:
        raise ValueError(f"rig {rig.name}: [gcode] {sorted(bad)[0]}: unknown key; allowed: work_offsets_mm")
    offsets = table.get("work_offsets_mm", {})
    allowed = {f"G{n}" for n in range(54, 60)}
    out = {}
    for k, v in offsets.items():
        if k not in allowed:
            raise ValueError(f"rig {rig.name}: [gcode] work_offsets_mm.{k}: allowed G54-G59")
        if not (isinstance(v, list) and len(v) == 2 and all(isinstance(c, (int, float)) for c in v)):
            raise ValueError(f"rig {rig.name}: [gcode] work_offsets_mm.{k} = {v!r}: expected [x_mm, y_mm]")
        out[k] = (float(v[0]), float(v[1]))
    return out


def check_path_fits(rig, ref) -> None:
    """Refuse a path that leaves the rig's soft limits, or a rig without the two axes, before
    anything moves (the run would only trip soft_limit)."""
    try:
        need("cnc", {s.name: s.kind for s in rig.drivers.specs}, "a contour run")
    except ValueError as exc:
        raise ValueError(f"rig {rig.name} ({rig.machine}): {exc}") from None
    for lim in rig.safety.of_kind("soft_limits"):
        for axis, pos in (("x", ref.x), ("y", ref.y)):
            if axis in lim.limits_mm:
                lo, hi = lim.limits_mm[axis]
                if pos.min() < lo or pos.max() > hi:
                    raise ValueError(f"the path runs {axis} over [{pos.min():.3f}, {pos.max():.3f}] mm, outside the rig's "
                                     f"soft limits [{lo:g}, {hi:g}] mm; make it smaller (--size) or move it")


def windows(ref, k: np.ndarray) -> tuple[dict, np.ndarray]:
    """Corner windows and the steady-state mask over the record's samples ``k`` (from 0)."""
    T = ref.T
    events = dict(ref.corner_k)
    # axis reversals of the reference (corners of the diamond are reversals too)
    vx = np.diff(ref.x[:ref.moving_samples])
    vy = np.diff(ref.y[:ref.moving_samples])
    rev = []
    for v in (vx, vy):
        sgn = np.sign(np.where(np.abs(v) < 1e-12, 0, v))
        nz = np.nonzero(sgn)[0]
        flips = nz[1:][sgn[nz[1:]] != sgn[nz[:-1]]]
        rev.extend(int(i) for i in flips)
    # starts from rest and stops inside the path (the path's own end is not one: Paper I's golden
    # windows run up to it; a law that previews the reference steps there, see docs/paper1.md)
    speed = np.hypot(vx, vy) / T
    jump = np.abs(np.diff(speed))
    limit = np.maximum(SPEED_JUMP_MIN_MM_S, SPEED_JUMP_SHARE * np.maximum(speed[1:], speed[:-1]))
    rev.extend(int(i) for i in np.nonzero(jump > limit)[0] + 1)
    steady = (k * T >= START_S) & (k < ref.moving_samples)
    for kc in list(events.values()) + rev:
        steady &= ~((k >= kc - BEFORE_S / T) & (k <= kc + AFTER_S / T))
    return events, steady


def axis_smoothness(r: dict, steady: np.ndarray, k: np.ndarray, ref) -> dict:
    """The feed drives' command smoothness (:mod:`experiments.smoothness`) over the steady windows
    less the last ``BEFORE_S`` before the path's end (a law that previews the reference steps
    there, where it stops from full feed within a sample; the error figures keep Paper I's
    windows, which run up to the end), and over the whole run."""
    calm = steady & (k < ref.moving_samples - BEFORE_S / ref.T)
    return smoothness.of_outputs(r["applied"], list(r["output_names"]), {"steady": calm, "run": np.ones(len(k), bool)},
                                 ref.T, only=("u_x", "u_y"))


def metrics(record: str, path, ref, corner_window_s: float = CORNER_WINDOW_S) -> dict:
    r = load(record)
    # the controller's reference starts at the first sample it commanded (in realtime the gateway
    # may run, outputs safe, before the controller connects): judge from there
    commanded = np.nonzero(np.all(np.isfinite(r["requested"]), axis=1))[0]
    i0 = int(commanded[0]) if len(commanded) else 0
    r = {key: (v[i0:] if isinstance(v, np.ndarray) and len(v) == len(r["k"]) else v) for key, v in r.items()}
    names = r["signal_names"]
    x = r["signals"][:, names.index("x_mm")]
    y = r["signals"][:, names.index("y_mm")]
    k = r["k"] - r["k"][0]
    idx = np.clip(k, 0, len(ref.x) - 1)
    ex = ref.x[idx] - x
    ey = ref.y[idx] - y
    cont = path.distance(np.c_[x, y])
    th = ref.theta[idx]
    rho = ref.rho[idx]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(np.isinf(rho), 0.0, 1.0 / rho)
    est = (np.sin(th) + ex * inv / 2) * ex - (np.cos(th) + ey * inv / 2) * ey      # eq. (26)-(27)
    events, steady = windows(ref, k)
    # a G-code program's travel (the tool above the part) is not contour: it is left out of every figure
    cut = ref.cutting[idx] if ref.cutting is not None else np.ones(len(k), bool)
    steady &= cut
    um = 1e3

    def mx(a, mask=None):
        a = np.abs(a if mask is None else a[mask])
        return round(float(a.max()) * um, 4) if len(a) else None

    def rms(a, mask):
        a = a[mask]
        return round(float(np.sqrt(np.mean(a * a))) * um, 4) if len(a) else None

    corners = {}
    for name, kc in events.items():
        w = (k >= kc) & (k <= kc + corner_window_s / ref.T) & cut
        corners[name] = {"ex": mx(ex, w), "ey": mx(ey, w), "contour": mx(cont, w), "contour_estimate": mx(est, w)}
    u = r["applied"]
    sat = np.any(np.abs(u) >= 9.999, axis=1)
    sm = axis_smoothness(r, steady, k, ref)
    return {
        "max_transient_um": {"ex": mx(ex, cut), "ey": mx(ey, cut), "contour": mx(cont, cut), "contour_estimate": mx(est, cut)},
        "corners": corners,
        "steady_rms_um": {"ex": rms(ex, steady), "ey": rms(ey, steady), "contour": rms(cont, steady),
                          "contour_estimate": rms(est, steady)},
        "steady_samples": int(steady.sum()),
        "travel_samples": int((~cut).sum()),
        "saturated_fraction": round(float(sat.mean()), 5),
        "smoothness": sm,
        "smoothness_steady_worst": smoothness.worst(sm),
        "samples": int(len(k)),
        "missed_commands": int(r["missed"].sum()),
        "faults": sorted({e["kind"] for e in r["events"] if e["latched"]}),
        "realtime_factor": round(float(r["t_s"][-1] - r["t_s"][0]) / max(1e-9, float(r["wall_s"][-1] - r["wall_s"][0])), 2),
        "record": record,
    }
