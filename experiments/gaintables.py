"""The gain tables the controllers need, built (or found) off line before a run: what ``hil build
gains``, ``hil run contour|milling`` and the regression suites call. It imports no experiment, so
the experiments that need a table import it without a circle.
"""
from __future__ import annotations

import sys

from controllers import contour, milling
from controllers.base import parse_settings
from controllers.contour import ContourSettings
from controllers.gains import CONTOUR, GainTable
from controllers.milling import MillingSettings, load_model


def ensure_gains(settings: list[str] | object, progress: bool = True) -> dict:
    """Build (or find) the gain table for hierarchical-controller settings (``--set`` pairs or a
    ``ContourSettings``); what was done, as a dict."""
    s = settings if isinstance(settings, ContourSettings) else parse_settings(ContourSettings, list(settings))
    if s.q <= 0:
        return {"needed": False, "why": "q = 0: the gain does not depend on the contour direction"}
    x, y, w, n = contour.table_inputs(s)
    law = contour.smooth_law(s)
    desc = f"gain table q={s.q:g} q_b={s.q_b:g}" + ("" if law is None else f" (smooth law, smoothing {law.smoothing:g})")
    return _cached_table(x, y, w, n, CONTOUR, progress, desc, law) | {
        "q": s.q, "q_b": s.q_b, "r_b": s.r_b, "voltage_law": s.voltage_law}


def ensure_milling_gains(settings, progress: bool = True) -> dict:
    """The milling controller's gain table (form ``force``) for ``MillingSettings`` or ``--set`` pairs."""
    s = settings if isinstance(settings, MillingSettings) else parse_settings(MillingSettings, list(settings))
    if s.q <= 0:
        return {"needed": False, "why": "q = 0: the gain does not depend on the force aggregation"}
    x, y, w, n, agg = milling.table_inputs(s, load_model(s))
    law = contour.smooth_law(s)
    desc = f"milling gain table q={s.q:g} q_b={s.q_b:g}" + ("" if law is None else f" (smooth law, smoothing {law.smoothing:g})")
    return _cached_table(x, y, w, n, agg, progress, desc, law) | {
        "q": s.q, "q_b": s.q_b, "r_b": s.r_b, "form": agg.form, "c_max": agg.c_max, "c_scale": agg.c_scale,
        "voltage_law": s.voltage_law}


def _cached_table(x, y, w, n, agg, progress: bool, desc: str, law=None) -> dict:
    bar = None
    if GainTable.load(x, y, w, n, agg, law) is None and progress and sys.stderr.isatty():   # no bar in a log
        from tqdm import tqdm
        bar = tqdm(total=n + 2, desc=f"{desc} ({n + 2}x{n + 2} DAREs)", unit="row", file=sys.stderr, leave=False)
    try:
        t = GainTable.cached(x, y, w, n, progress=(lambda i, total: bar.update(1)) if bar is not None else None, agg=agg,
                             law=law)
    finally:
        if bar is not None:
            bar.close()
    return {"needed": True, "path": t.meta["path"], "cached": t.meta["cached"], "grid": t.n,
            "build_s": t.meta.get("build_s"), "version": t.meta["version"]}
