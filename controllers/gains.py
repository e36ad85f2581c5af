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
"""
from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import numpy as np

from hilconf import artifacts

from .errorspace import AxisModel, Weights, bottom_level, exact_gain

TABLE_VERSION = 1
C_RANGE = 1.5


def cache_dir() -> Path:
    return artifacts.cache_dir("gains")


def _key(x: AxisModel, y: AxisModel, w: Weights, n: int) -> str:
    blob = json.dumps({"v": TABLE_VERSION, "x": [x.tau_s, x.K, x.T], "y": [y.tau_s, y.K, y.T],
                       "w": [w.q, w.q_b, w.r_b], "n": n, "range": C_RANGE}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _cubic_weights(f: float) -> np.ndarray:
    f2 = f * f
    f3 = f2 * f
    return np.array([-0.5 * f3 + f2 - 0.5 * f, 1.5 * f3 - 2.5 * f2 + 1.0, -1.5 * f3 + 2.0 * f2 + 0.5 * f, 0.5 * f3 - 0.5 * f2])


class GainTable:
    def __init__(self, table: np.ndarray, n: int, meta: dict):
        self.table = table                  # (n+2, n+2, 12): gains at the padded grid nodes
        self.n = n
        self.h = 2 * C_RANGE / (n - 1)
        self.lo = -C_RANGE - self.h
        self.meta = meta
        self._flat = table.reshape(n + 2, n + 2, 12)

    @classmethod
    def build(cls, x: AxisModel, y: AxisModel, w: Weights, n: int = 61, progress=None) -> "GainTable":
        A, B = bottom_level(x, y)
        h = 2 * C_RANGE / (n - 1)
        grid = -C_RANGE + h * np.arange(-1, n + 1)
        tab = np.empty((n + 2, n + 2, 12))
        t0 = time.perf_counter()
        for i, cx in enumerate(grid):
            for j, cy in enumerate(grid):
                tab[i, j] = exact_gain(A, B, w, float(cx), float(cy)).ravel()
            if progress is not None:
                progress(i + 1, n + 2)
        meta = {"q": w.q, "q_b": w.q_b, "r_b": w.r_b, "n": n, "build_s": round(time.perf_counter() - t0, 3),
                "x": [x.tau_s, x.K, x.T], "y": [y.tau_s, y.K, y.T], "version": TABLE_VERSION}
        return cls(tab, n, meta)

    @staticmethod
    def path_for(x: AxisModel, y: AxisModel, w: Weights, n: int = 61) -> Path:
        return cache_dir() / f"gains-{_key(x, y, w, n)}.npz"

    @classmethod
    def load(cls, x: AxisModel, y: AxisModel, w: Weights, n: int = 61) -> "GainTable | None":
        """The cached table for exactly these inputs, or None (missing, damaged, or another version)."""
        path = cls.path_for(x, y, w, n)
        if not path.is_file():
            return None
        try:
            z = np.load(path, allow_pickle=False)
            t = cls(z["table"], int(z["n"]), json.loads(str(z["meta"])))
        except (OSError, ValueError, KeyError):
            return None
        if t.meta.get("version") != TABLE_VERSION or t.table.shape != (n + 2, n + 2, 12):
            return None
        t.meta["path"] = str(path)
        return t

    @classmethod
    def cached(cls, x: AxisModel, y: AxisModel, w: Weights, n: int = 61, progress=None) -> "GainTable":
        """The cached table, built and stored first if it is missing or damaged (off line only)."""
        t = cls.load(x, y, w, n)
        if t is not None:
            t.meta["cached"] = True
            return t
        path = cls.path_for(x, y, w, n)
        path.unlink(missing_ok=True)               # a damaged artifact is rebuilt, not trusted
        t = cls.build(x, y, w, n, progress)
        artifacts.write_atomic(path, lambda tmp: np.savez(tmp, table=t.table, n=n, meta=json.dumps(t.meta)))
        t.meta["path"] = str(path)
        t.meta["cached"] = False
        return t

    def lookup(self, c_x: float, c_y: float) -> np.ndarray:
        """K_b (2 x 6) at (c_x, c_y), clamped to the table's range."""
        u = (min(max(c_x, -C_RANGE), C_RANGE) - self.lo) / self.h
        v = (min(max(c_y, -C_RANGE), C_RANGE) - self.lo) / self.h
        i = min(int(u), self.n)
        j = min(int(v), self.n)
        blk = self._flat[i - 1:i + 3, j - 1:j + 3].reshape(4, -1)
        return (_cubic_weights(v - j) @ (_cubic_weights(u - i) @ blk).reshape(4, -1)).reshape(2, 6)


def accuracy(table: GainTable, x: AxisModel, y: AxisModel, w: Weights, samples: int = 400, seed: int = 0) -> dict:
    """Worst and median relative error of the table against the exact DARE gain (random points)."""
    A, B = bottom_level(x, y)
    rng = np.random.default_rng(seed)
    errs = []
    for cx, cy in rng.uniform(-C_RANGE, C_RANGE, size=(samples, 2)):
        Ke = exact_gain(A, B, w, float(cx), float(cy))
        errs.append(float(np.max(np.abs(table.lookup(float(cx), float(cy)) - Ke)) / np.max(np.abs(Ke))))
    return {"max_rel_err": max(errs), "median_rel_err": float(np.median(errs)), "points": samples}
