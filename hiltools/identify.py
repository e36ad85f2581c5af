"""``hil identify cnc``: fit each axis's ``tau`` and ``K`` from an open-loop record;
``hil identify paste``: the paste's bulk-velocity line from the steady points of a record.

The axis is ``tau x'' + x' = K u - Ff``; with the voltage held over each period its positions obey
exactly (the zero-order-hold model, REFERENCE.md)

    dx(k+1) = p dx(k) + b1' u(k) + b2' u(k-1) - c sign(v),      dx(k) = x(k) - x(k-1),

with ``p = exp(-T/tau)``, ``b1' + b2' = K T (1 - p)``, and ``c`` the Coulomb friction's share (a
constant against the motion between reversals). Least squares over the samples where the axis
moves steadily one way (speed above ``min_speed_mm_s`` and no reversal in the window) gives
``p, b1', b2', c``; then ``tau = -T / ln p`` and ``K = (b1' + b2') / (T (1 - p))``. The encoder's
quantisation (0.1075 um) is noise on ``dx`` small against the ~5-100 counts per period moved.
"""
from __future__ import annotations

import math

import numpy as np

from . import launch
from .records import load


def fit_axis(x_mm: np.ndarray, u_V: np.ndarray, T: float, min_speed_mm_s: float = 1.0) -> dict:
    dx = np.diff(x_mm)                       # dx[i] = x[i+1] - x[i]
    # rows: predict dx[i+1] from dx[i], u[i+1], u[i]  (u[i+1] is applied over [i+1, i+2])
    y = dx[1:]
    d0 = dx[:-1]
    u1 = u_V[1:-1]
    u0 = u_V[:-2]
    s = np.sign(d0)
    speed = np.abs(d0) / T
    steady = (speed > min_speed_mm_s) & (np.sign(y) == s)
    if steady.sum() < 50:
        raise ValueError(f"only {int(steady.sum())} usable samples (axis moving faster than {min_speed_mm_s} mm/s); "
                         "drive it with larger or longer voltage steps")
    A = np.column_stack([d0, u1, u0, s])[steady]
    coef, *_ = np.linalg.lstsq(A, y[steady], rcond=None)
    p, b1, b2, c = coef
    if not 0 < p < 1:
        raise ValueError(f"fitted pole p = {p:.6f} is not in (0, 1): the record does not look like a first-order drive")
    tau = -T / math.log(p)
    K = (b1 + b2) / (T * (1 - p))
    resid = y[steady] - A @ coef
    return {"tau_s": tau, "K": K, "coulomb_mm_s": c / (T * (1 - p)) * -1.0,
            "fit_rms_um": float(np.sqrt(np.mean(resid ** 2)) * 1e3), "samples_used": int(steady.sum())}


#: the excitation ``hil identify cnc`` gives both feed axes (the playback controller's steps)
CNC_EXCITATION = ("signal=steps", "amplitude_V=6.0", "min_V=1.5", "hold_min_s=0.04", "hold_max_s=0.12", "seed=11")


def identify_cnc(rig, rig_arg: str, overrides: list[str], mode: str, record: str, duration_s: float = 6.0,
                 start_devices: bool = True) -> dict:
    """Both feed axes identified through the gateway: ``duration_s`` of voltage steps (the record
    kept at ``record``), then :func:`identify_record`. What ``hil identify cnc`` runs, and what a
    suite that needs the rig's friction identifies first."""
    launch.run_session(rig, rig_arg, overrides, mode, record, duration_s, "playback",
                       [*CNC_EXCITATION, f"duration_s={duration_s}"], start_devices=start_devices,
                       timeout_s=max(120.0, 20 * duration_s))
    return identify_record(record)


def identify_record(path: str, axes: tuple[str, ...] = ("x", "y")) -> dict:
    r = load(path)
    names, outs = r["signal_names"], r["output_names"]
    T = float(r["attrs"].get("sample_period_s", 1e-3))
    out = {}
    for a in axes:
        try:
            xi = names.index(f"{a}_mm")
            ui = outs.index(f"u_{a}")
        except ValueError:
            raise ValueError(f"record {path} has no {a}_mm input or u_{a} output") from None
        out[a] = fit_axis(r["signals"][:, xi], r["applied"][:, ui], T)
    return out


def identify_paste_record(path: str, points: list[dict], ram: str = "ram", force: str = "force_N") -> dict:
    """Paper III's fit ``V_a = slope F + offset`` over the steady windows ``points`` (each with the
    sample range ``k0``..``k1`` the controller held one constant ram speed over): from the record,
    each window's mean force and the ram's mean speed (its travel over the window)."""
    r = load(path)
    names = r["signal_names"]
    try:
        xi, fi = names.index(f"{ram}_mm"), names.index(force)
    except ValueError:
        raise ValueError(f"record {path} has no {ram}_mm or {force} input") from None
    k = r["k"]
    T = float(r["attrs"].get("sample_period_s", 1e-3))
    rows = []
    for p in points:
        sel = (k >= p["k0"]) & (k <= p["k1"])
        if sel.sum() < 10:
            raise ValueError(f"window {p['k0']}..{p['k1']} has {int(sel.sum())} samples in the record")
        x = r["signals"][sel, xi]
        kk = k[sel]
        v = (x[-1] - x[0]) / ((kk[-1] - kk[0]) * T)
        rows.append({"speed_mm_s": round(float(v), 6), "force_N": round(float(np.mean(r["signals"][sel, fi])), 2),
                     "steady": bool(p.get("steady", True)), "drift_N_s": p.get("drift_N_s")})
    if len(rows) < 2:
        raise ValueError(f"{len(rows)} steady point(s): a line needs two")
    F = np.array([q["force_N"] for q in rows])
    V = np.array([q["speed_mm_s"] * 1e3 for q in rows])           # um/s
    slope, offset = np.polyfit(F, V, 1)
    pred = slope * F + offset
    ss = float(np.sum((V - V.mean()) ** 2))
    r2 = 1.0 - float(np.sum((V - pred) ** 2)) / ss if ss > 0 else 1.0
    return {"slope_um_s_per_N": float(slope), "offset_um_s": float(offset), "r2": r2, "points": rows}
