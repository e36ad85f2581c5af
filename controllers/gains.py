"""The optimal gain ``K_b(c_x, c_y)`` of the hierarchical controller, off line and cached.

A curve needs the gain for a new ``C(k)`` every sample, and one 6x6 DARE costs ~0.35-0.6 ms
here: too much for the 1 ms loop. So the gain is tabulated over ``[-1.5, 1.5]^2`` (Paper I's
range of c_x, c_y) on a ``n x n`` grid (one extra node each side) and read back with bicubic
(Catmull-Rom) interpolation. Measured (``hil bench gains``): with n = 61 the worst relative error
against the exact DARE gain is ~2e-4 for the most contour-weighted case (q = 0.1, q_b = 1e-3) and
~1e-7 for the least, at ~6 us per lookup; bilinear on the same grid reaches 2e-3, which is why it
is bicubic.

Tables are artifacts built off line by ``hil build gains`` (:meth:`GainTable.cached`) and cached
as ``.npz`` under ``$HIL_CACHE`` (default ``~/.cache/hil``, then ``gains/``), named by a hash of
everything they depend on (both axis models, T, q, q_b, r_b, the grid and :data:`TABLE_VERSION`),
so a changed model or weight never reuses a stale table. A controller only *loads* one
(:meth:`GainTable.load`); a missing one is refused with the command that builds it.

The same machinery serves Paper II's force aggregation (:class:`Aggregation`, form ``force``:
``C = [0 -c_x c_x 0 -c_y c_y]``), whose ``c_x, c_y = -(60/T) Omega V_x,y`` are N/mm and span four
decades (0 where an axis stands still, ~1e4-1e5 N/mm in a cut). There the nodes are uniform in
``asinh(c / c_scale)``: dense near 0, where the gain turns from the decentralized one towards
the force-weighted one, and sparse where it has settled.
"""
from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hilconf import artifacts

from .errorspace import AGGREGATION_FORMS, AxisModel, SmoothLaw, Weights, bottom_level, exact_gain, smooth_gain

TABLE_VERSION = 1
C_RANGE = 1.5


@dataclass(frozen=True)
class Aggregation:
    """Which aggregation row the table is for and the range of ``c_x, c_y`` it covers.

    ``form``: :data:`controllers.errorspace.AGGREGATION_FORMS`; ``c_max``: the table covers
    ``[-c_max, c_max]^2`` (a lookup outside is clamped); ``c_scale`` > 0: the nodes are uniform in
    ``asinh(c / c_scale)`` rather than in ``c``."""

    form: str = "contour"
    c_max: float = C_RANGE
    c_scale: float = 0.0

    def __post_init__(self):
        if self.form not in AGGREGATION_FORMS:
            raise ValueError(f"aggregation form {self.form!r} is not one of {AGGREGATION_FORMS}")
        if not (math.isfinite(self.c_max) and self.c_max > 0) or not (math.isfinite(self.c_scale) and self.c_scale >= 0):
            raise ValueError(f"aggregation range c_max = {self.c_max}, c_scale = {self.c_scale}: need c_max > 0, c_scale >= 0")

    def warp(self, c: float) -> float:
        return math.asinh(c / self.c_scale) if self.c_scale > 0 else c

    def unwarp(self, u):
        return self.c_scale * np.sinh(u) if self.c_scale > 0 else u


#: Paper I's table: the contour row over Paper I's range [-1.5, 1.5], uniform nodes.
CONTOUR = Aggregation()


def cache_dir() -> Path:
    return artifacts.cache_dir("gains")


def _key(x: AxisModel, y: AxisModel, w: Weights, n: int, agg: Aggregation = CONTOUR, law: SmoothLaw | None = None) -> str:
    d = {"v": TABLE_VERSION, "x": [x.tau_s, x.K, x.T], "y": [y.tau_s, y.K, y.T],
         "w": [w.q, w.q_b, w.r_b], "n": n, "range": C_RANGE}
    if agg != CONTOUR:             # Paper I's keys are what they were: its cached tables stay valid
        d.update(range=agg.c_max, form=agg.form, scale=agg.c_scale)
    if law is not None:            # the smooth law's gains (2 x 8): another table; its weight on (b1'+b2') du
        d.update(law="smooth", smoothing=law.smoothing, du_weight="b1p+b2p")
    blob = json.dumps(d, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def width(law: SmoothLaw | None) -> int:
    """Entries per node: the paper's law's 2 x 6 gain, or the smooth law's 2 x 8."""
    return 12 if law is None else 16


def law_gain(x: AxisModel, y: AxisModel, w: Weights, cx: float, cy: float, form: str, law: SmoothLaw | None) -> np.ndarray:
    """The exact gain at one node: the paper's law's K_b, or the smooth law's K (``law``)."""
    if law is None:
        A, B = bottom_level(x, y)
        return exact_gain(A, B, w, cx, cy, form)
    return smooth_gain(x, y, w, law, cx, cy, form)


def _cubic_weights(f: float) -> np.ndarray:
    f2 = f * f
    f3 = f2 * f
    return np.array([-0.5 * f3 + f2 - 0.5 * f, 1.5 * f3 - 2.5 * f2 + 1.0, -1.5 * f3 + 2.0 * f2 + 0.5 * f, 0.5 * f3 - 0.5 * f2])


class GainTable:
    def __init__(self, table: np.ndarray, n: int, meta: dict, agg: Aggregation = CONTOUR):
        self.table = table                  # (n+2, n+2, 12 or 16): gains (2x6 or 2x8) at the padded grid nodes
        self.n = n
        self.agg = agg
        self.c_max = agg.c_max
        W = agg.warp(agg.c_max)
        self.h = 2 * W / (n - 1)
        self.lo = -W - self.h
        self._warp = agg.warp if agg.c_scale > 0 else None
        self.meta = meta
        self._flat = table.reshape(n + 2, n + 2, table.shape[-1])
        self._shape = (2, table.shape[-1] // 2)

    @staticmethod
    def nodes(n: int, agg: Aggregation = CONTOUR) -> np.ndarray:
        """The ``n + 2`` node values of c (one extra each side, for the bicubic stencil)."""
        W = agg.warp(agg.c_max)
        h = 2 * W / (n - 1)
        return agg.unwarp(-W + h * np.arange(-1, n + 1))

    @classmethod
    def build(cls, x: AxisModel, y: AxisModel, w: Weights, n: int = 61, progress=None,
              agg: Aggregation = CONTOUR, law: SmoothLaw | None = None) -> "GainTable":
        grid = cls.nodes(n, agg)
        tab = np.empty((n + 2, n + 2, width(law)))
        t0 = time.perf_counter()
        for i, cx in enumerate(grid):
            for j, cy in enumerate(grid):
                tab[i, j] = law_gain(x, y, w, float(cx), float(cy), agg.form, law).ravel()
            if progress is not None:
                progress(i + 1, n + 2)
        meta = {"q": w.q, "q_b": w.q_b, "r_b": w.r_b, "n": n, "build_s": round(time.perf_counter() - t0, 3),
                "x": [x.tau_s, x.K, x.T], "y": [y.tau_s, y.K, y.T], "version": TABLE_VERSION,
                "form": agg.form, "c_max": agg.c_max, "c_scale": agg.c_scale,
                "law": "paper" if law is None else "smooth", "smoothing": None if law is None else law.smoothing}
        return cls(tab, n, meta, agg)

    @staticmethod
    def path_for(x: AxisModel, y: AxisModel, w: Weights, n: int = 61, agg: Aggregation = CONTOUR,
                 law: SmoothLaw | None = None) -> Path:
        return cache_dir() / f"gains-{_key(x, y, w, n, agg, law)}.npz"

    @classmethod
    def load(cls, x: AxisModel, y: AxisModel, w: Weights, n: int = 61, agg: Aggregation = CONTOUR,
             law: SmoothLaw | None = None) -> "GainTable | None":
        """The cached table for exactly these inputs, or None (missing, damaged, or another version)."""
        path = cls.path_for(x, y, w, n, agg, law)
        if not path.is_file():
            return None
        try:
            z = np.load(path, allow_pickle=False)
            t = cls(z["table"], int(z["n"]), json.loads(str(z["meta"])), agg)
        except (OSError, ValueError, KeyError):
            return None
        if t.meta.get("version") != TABLE_VERSION or t.table.shape != (n + 2, n + 2, width(law)):
            return None
        t.meta["path"] = str(path)
        return t

    @classmethod
    def cached(cls, x: AxisModel, y: AxisModel, w: Weights, n: int = 61, progress=None,
               agg: Aggregation = CONTOUR, law: SmoothLaw | None = None) -> "GainTable":
        """The cached table, built and stored first if it is missing or damaged (off line only)."""
        t = cls.load(x, y, w, n, agg, law)
        if t is not None:
            t.meta["cached"] = True
            return t
        path = cls.path_for(x, y, w, n, agg, law)
        path.unlink(missing_ok=True)               # a damaged artifact is rebuilt, not trusted
        t = cls.build(x, y, w, n, progress, agg, law)
        artifacts.write_atomic(path, lambda tmp: np.savez(tmp, table=t.table, n=n, meta=json.dumps(t.meta)))
        t.meta["path"] = str(path)
        t.meta["cached"] = False
        return t

    def lookup(self, c_x: float, c_y: float) -> np.ndarray:
        """K_b (2 x 6, or the smooth law's 2 x 8) at (c_x, c_y), clamped to the table's range."""
        m = self.c_max
        c_x = -m if c_x < -m else (m if c_x > m else c_x)
        c_y = -m if c_y < -m else (m if c_y > m else c_y)
        if self._warp is not None:
            c_x, c_y = self._warp(c_x), self._warp(c_y)
        u = (c_x - self.lo) / self.h
        v = (c_y - self.lo) / self.h
        i = min(int(u), self.n)
        j = min(int(v), self.n)
        blk = self._flat[i - 1:i + 3, j - 1:j + 3].reshape(4, -1)
        return (_cubic_weights(v - j) @ (_cubic_weights(u - i) @ blk).reshape(4, -1)).reshape(self._shape)


def accuracy(table: GainTable, x: AxisModel, y: AxisModel, w: Weights, samples: int = 400, seed: int = 0,
             law: SmoothLaw | None = None) -> dict:
    """Worst and median relative error of the table against the exact DARE gain (random points,
    uniform in the table's node coordinate: in c, or in asinh(c / c_scale))."""
    rng = np.random.default_rng(seed)
    agg = table.agg
    W = agg.warp(agg.c_max)
    errs = []
    for cx, cy in agg.unwarp(rng.uniform(-W, W, size=(samples, 2))):
        Ke = law_gain(x, y, w, float(cx), float(cy), agg.form, law)
        errs.append(float(np.max(np.abs(table.lookup(float(cx), float(cy)) - Ke)) / np.max(np.abs(Ke))))
    return {"max_rel_err": max(errs), "median_rel_err": float(np.median(errs)), "points": samples}
