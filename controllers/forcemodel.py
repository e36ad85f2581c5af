"""Paper II's process model for the controller: the maximum normal machining force per spindle
revolution, eq. (18), its inverse for the reference feed (eq. 19-20) and its linearisation, the
aggregation of the force error onto the axis errors (eq. 21-24).

Eq. (18), as fitted here::

    F_n^max = K1 V_r^b1 (n^kc1 (n^2 + kc2 n + kc3)) (d^kd1 (d^2 + kd2 d + kd3))        N

with ``V_r`` the feed in mm/min, ``d`` the depth of cut in mm and ``n = N_s / 1000`` the spindle
speed in **thousands of rpm**: the same family of curves as the paper's (with rpm, ``kc2``, ``kc3``
and ``K1`` take factors of 1e3, 1e6 and 1e-3^(kc1+2)), but with every parameter of order one, so
the fit is well scaled.

Where the printed text and this module differ, and why:

- eq. (20) prints ``d^kd1 (d^2 + kd2 d + kd3)`` in a denominator, eq. (18) as a factor. A deeper
  cut needs more force, so it is a factor (eq. 18) in both places here.
- eq. (19) solves eq. (17) for ``V_r`` and fits a second curve to the result; with eq. (18) as the
  model the inverse is closed form, ``V_r = (F / (K1 g(n) h(d)))^(1/b1)``, and is used instead.

The aggregation (eq. 21-24): with ``V_x, V_y`` the measured axis feeds (mm/min, from one-sample
differences of the encoder positions, eq. 22) and ``V = |(V_x, V_y)|``,

    Omega = -K1 b1 V^(b1-2) g(n) h(d),   c_x = -(60/T) Omega V_x,   c_y = -(60/T) Omega V_y,
    e_F(k) = C(k) x_b(k),   C(k) = [0 -c_x c_x 0 -c_y c_y]                             (N/mm)

``c`` is computed as ``(60/T) K1 b1 g h V^(b1-1) (V_x / V)``: finite at V -> 0 for b1 > 1 (0 when
the tool stands still: no chip, no force to regulate).

The model is an artifact of ``hil identify milling`` (JSON, under ``$HIL_CACHE/milling``), fitted
with scipy's ``least_squares`` on the relative error (Paper II used a hand-written particle swarm;
it reports an RMS error of 0.26 %).
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from hilconf import artifacts

MODEL_VERSION = 1
PARAMS = ("K1", "b1", "kc1", "kc2", "kc3", "kd1", "kd2", "kd3")


class ForceModelError(ValueError):
    """A force model that is missing, damaged, or asked outside the range it was fitted on."""


def model_path(rig: str) -> Path:
    """Where ``hil identify milling --rig RIG`` keeps the rig's model."""
    return artifacts.cache_dir("milling") / f"{rig}.json"


@dataclass(frozen=True)
class ForceModel:
    """Eq. (18) with its parameters (n in 1000 rpm) and the ranges it was fitted over."""

    K1: float
    b1: float
    kc1: float
    kc2: float
    kc3: float
    kd1: float
    kd2: float
    kd3: float
    feed_mm_min: tuple[float, float] = (0.0, math.inf)
    spindle_rpm: tuple[float, float] = (0.0, math.inf)
    depth_mm: tuple[float, float] = (0.0, math.inf)
    rms_pct: float | None = None
    points: int = 0

    # ---- eq. (18)
    def spindle_factor(self, spindle_rpm: float) -> float:
        n = spindle_rpm / 1000.0
        return n ** self.kc1 * (n * n + self.kc2 * n + self.kc3)

    def depth_factor(self, depth_mm: float) -> float:
        d = depth_mm
        return d ** self.kd1 * (d * d + self.kd2 * d + self.kd3)

    def force_N(self, feed_mm_min, spindle_rpm, depth_mm):
        """F_n^max (N) at feed (mm/min), spindle (rpm), depth of cut (mm); arrays broadcast."""
        n = np.asarray(spindle_rpm, float) / 1000.0
        d = np.asarray(depth_mm, float)
        g = n ** self.kc1 * (n * n + self.kc2 * n + self.kc3)
        h = d ** self.kd1 * (d * d + self.kd2 * d + self.kd3)
        return self.K1 * np.asarray(feed_mm_min, float) ** self.b1 * g * h

    # ---- eq. (19)-(20): the reference feed
    def check_process(self, spindle_rpm: float, depth_mm: float) -> None:
        """Refuse a spindle speed or depth of cut outside the range the model was fitted over."""
        for what, v, (lo, hi), unit in (("spindle speed", spindle_rpm, self.spindle_rpm, "rpm"),
                                       ("depth of cut", depth_mm, self.depth_mm, "mm")):
            if not lo <= v <= hi:
                raise ForceModelError(f"{what} {v:g} {unit} is outside the force model's range [{lo:g}, {hi:g}] {unit}; "
                                      f"identify over a wider range (hil identify milling --spindles/--depths)")
        if self.depth_factor(depth_mm) <= 0 or self.spindle_factor(spindle_rpm) <= 0:
            raise ForceModelError(f"the force model is not positive at {spindle_rpm:g} rpm, {depth_mm:g} mm")

    def feed_for(self, force_N: float, spindle_rpm: float, depth_mm: float) -> float:
        """The feed (mm/min) at which F_n^max is ``force_N``: eq. (18) solved for V_r."""
        self.check_process(spindle_rpm, depth_mm)
        if not force_N > 0:
            raise ForceModelError(f"reference force {force_N} N must be > 0")
        k = self.K1 * self.spindle_factor(spindle_rpm) * self.depth_factor(depth_mm)
        return (force_N / k) ** (1.0 / self.b1)

    # ---- eq. (21)-(24): the aggregation
    def aggregation_gain(self, spindle_rpm: float, depth_mm: float, T: float) -> float:
        """``G`` with ``c = G V^(b1-1) V_x / V`` (V in mm/min): ``(60/T) K1 b1 g(n) h(d)``, N/mm per (mm/min)^(b1-1)."""
        return 60.0 / T * self.K1 * self.b1 * self.spindle_factor(spindle_rpm) * self.depth_factor(depth_mm)

    def c_at(self, feed_mm_min: float, spindle_rpm: float, depth_mm: float, T: float) -> float:
        """|c| (N/mm) at a feed: the size of the aggregation row there."""
        return self.aggregation_gain(spindle_rpm, depth_mm, T) * feed_mm_min ** (self.b1 - 1.0)

    # ---- the artifact
    def to_json(self) -> dict:
        d = asdict(self)
        d["version"] = MODEL_VERSION
        d["units"] = {"force": "N", "feed": "mm/min", "spindle": "1000 rpm inside eq. (18); ranges in rpm", "depth": "mm"}
        return d

    @classmethod
    def from_json(cls, d: dict) -> "ForceModel":
        if d.get("version") != MODEL_VERSION:
            raise ForceModelError(f"force model version {d.get('version')!r}, this software reads {MODEL_VERSION}")
        try:
            kw = {k: float(d[k]) for k in PARAMS}
            for k in ("feed_mm_min", "spindle_rpm", "depth_mm"):
                lo, hi = d[k]
                kw[k] = (float(lo), float(hi))
        except (KeyError, TypeError, ValueError) as exc:
            raise ForceModelError(f"force model is damaged: {exc!r}") from None
        return cls(**kw, rms_pct=d.get("rms_pct"), points=int(d.get("points", 0)))

    def save(self, path: Path) -> Path:
        text = json.dumps(self.to_json(), indent=2)
        return artifacts.write_atomic(Path(path), lambda tmp: Path(tmp).write_text(text))

    @classmethod
    def load(cls, where: str) -> "ForceModel":
        """``where``: a ``.json`` file, or a rig name (its model from ``hil identify milling``)."""
        path = Path(where) if where.endswith(".json") else model_path(where)
        if not path.is_file():
            rig = "RIG" if where.endswith(".json") else where
            raise ForceModelError(f"no force model at {path}; identify it first: hil identify milling --rig {rig}")
        try:
            return cls.from_json(json.loads(path.read_text()))
        except json.JSONDecodeError as exc:
            raise ForceModelError(f"{path} is not a force model: {exc}") from None


def fit(feed_mm_min, spindle_rpm, depth_mm, force_N) -> ForceModel:
    """Eq. (18) fitted to measured F_n^max points (scipy ``least_squares`` on the relative error,
    started from the power law ``K1 V^b1 n^a d^c`` fitted on logarithms)."""
    from scipy.optimize import least_squares

    V = np.asarray(feed_mm_min, float)
    n = np.asarray(spindle_rpm, float) / 1000.0
    d = np.asarray(depth_mm, float)
    F = np.asarray(force_N, float)
    if not (len(V) == len(n) == len(d) == len(F)):
        raise ValueError("feed, spindle, depth and force must have one value per point")
    if len(F) < 2 * len(PARAMS):
        raise ValueError(f"{len(F)} points: eq. (18) has {len(PARAMS)} parameters; at least {2 * len(PARAMS)} points are needed")
    if np.any(F <= 0) or np.any(V <= 0) or np.any(n <= 0) or np.any(d <= 0):
        raise ValueError("every feed, spindle speed, depth and force must be > 0")
    if len(np.unique(n)) < 3 or len(np.unique(d)) < 3:
        raise ValueError("eq. (18) has a quadratic factor in spindle speed and in depth: at least 3 of each are needed")
    # the power law on logarithms: log F = log K1 + b1 log V + (kc1 + 2) log n + (kd1 + 2) log d
    X = np.c_[np.ones_like(V), np.log(V), np.log(n), np.log(d)]
    beta, *_ = np.linalg.lstsq(X, np.log(F), rcond=None)
    x0 = np.array([beta[0], beta[1], beta[2] - 2.0, 0.0, 0.0, beta[3] - 2.0, 0.0, 0.0])

    def model(p):
        lk, b1, kc1, kc2, kc3, kd1, kd2, kd3 = p
        return np.exp(lk) * V ** b1 * n ** kc1 * (n * n + kc2 * n + kc3) * d ** kd1 * (d * d + kd2 * d + kd3)

    def residual(p):
        with np.errstate(over="ignore", invalid="ignore"):    # a trial step far out: a large residual, not a warning
            r = model(p) / F - 1.0
        return np.where(np.isfinite(r), r, 1e6)

    res = least_squares(residual, x0, method="lm", x_scale="jac", max_nfev=20000)
    rel = model(res.x) / F - 1.0
    lk, b1, kc1, kc2, kc3, kd1, kd2, kd3 = (float(v) for v in res.x)
    return ForceModel(math.exp(lk), b1, kc1, kc2, kc3, kd1, kd2, kd3,
                      feed_mm_min=(float(V.min()), float(V.max())),
                      spindle_rpm=(float(n.min() * 1000), float(n.max() * 1000)),
                      depth_mm=(float(d.min()), float(d.max())),
                      rms_pct=float(100.0 * np.sqrt(np.mean(rel * rel))), points=int(len(F)))
