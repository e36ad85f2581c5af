"""Paper II's force reading, the same for the identification and the metrics: the largest lateral
force ``|(f_x, f_y)|`` (N) over each trailing spindle revolution of the 1 kHz dynamometer."""
from __future__ import annotations

import math

import numpy as np

from drivers.machines import need
from hiltools import launch


def rev_samples(spindle_rpm: float, T: float) -> int:
    """Samples that cover one spindle revolution (rounded up)."""
    return max(1, math.ceil(60.0 / (spindle_rpm * T) - 1e-9))


def per_rev_max(f: np.ndarray, w: int) -> np.ndarray:
    """The largest value over the ``w`` samples up to each sample (fewer at the start)."""
    from scipy.ndimage import maximum_filter1d
    if len(f) == 0:
        return f
    # origin shifts the window to end at the sample: [k - w + 1, k]
    return maximum_filter1d(f, size=w, origin=(w - 1) // 2, mode="nearest")


def lateral_force(r: dict, driver: str = "forces") -> np.ndarray:
    names = r["signal_names"]
    fx = r["signals"][:, names.index(f"{driver}_x_N")]
    fy = r["signals"][:, names.index(f"{driver}_y_N")]
    return np.hypot(fx, fy)


def need_milling_rig(rig, what: str) -> str:
    """The rig's dynamometer driver name; refuse a rig without one (before anything moves)."""
    kinds = {s.name: s.kind for s in rig.drivers.specs}
    try:
        need("cnc", kinds, what)
    except ValueError as exc:
        raise ValueError(f"rig {rig.name} ({rig.machine}): {exc}") from None
    dyn = [n for n, k in kinds.items() if k == "dynamometer"]
    if not dyn:
        raise ValueError(f"rig {rig.name} has no dynamometer driver: {what} measures the cutting force "
                         f"(use cnc-milling-virtual or a rig with a [drivers.NAME] kind = \"dynamometer\")")
    if launch.is_virtual(rig) and not rig.data.get("devices", {}).get("milling", {}).get("enabled", False):
        raise ValueError(f"rig {rig.name}: the virtual milling process is off ([devices.milling] enabled = false): "
                         f"nothing is cut; use cnc-milling-virtual or --set devices.milling.enabled=true")
    return dyn[0]
