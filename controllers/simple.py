"""Two simple controllers for first use and tests: ``playback`` (open loop) and ``pid``.

Axis naming: an output ``u_<axis>`` drives the input ``<axis>_mm`` (``u_x`` -> ``x_mm`` on the CNC,
``u_ram`` -> ``ram_mm`` on the FEF).
"""
from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hilconf import SettingsError, setting
from hillink.protocol import RigInfo, Sample

from .base import Controller, ControllerError
from .registry import controller


def axis_of(output: str) -> str:
    return output[2:] if output.startswith("u_") else output


@dataclass(frozen=True)
class PlaybackSettings:
    """file: a .csv or .npy of volts, one row per sample, one column per output (header optional).
    Without a file, a generated sequence: ``signal`` = "steps" (random steps of ``amplitude_V``
    between ``min_V`` and it, held ``hold_min_s``..``hold_max_s``, alternating sign so the axis
    stays near where it started), "sine" (``amplitude_V`` at ``frequency_hz``), "constant"
    (``amplitude_V``) or "zero", on the
    outputs in ``outputs`` (default all), for ``duration_s``. ``seed`` makes "steps" repeatable."""

    file: str = setting("", doc=".csv or .npy of volts (one column per output); empty: a generated signal")
    signal: str = setting("steps", choices=("steps", "sine", "constant", "zero"))
    outputs: list[str] = setting([], doc="the outputs it drives (default all)")
    amplitude_V: float = setting(4.0, unit="V", minval=-10.0, maxval=10.0)
    min_V: float = setting(1.0, unit="V", minval=0.0, maxval=10.0, doc="steps: the smallest step")
    hold_min_s: float = setting(0.05, unit="s", above=0.0, maxval=600.0, doc="steps: shortest hold")
    hold_max_s: float = setting(0.15, unit="s", above=0.0, maxval=600.0, doc="steps: longest hold")
    frequency_hz: float = setting(1.0, unit="Hz", minval=0.0, maxval=500.0, doc="sine frequency")
    duration_s: float = setting(2.0, unit="s", above=0.0, maxval=86400.0, doc="length of a generated signal")
    seed: int = setting(1, minval=0, doc="steps: random seed")
    repeat: bool = setting(False, doc="start again at the end instead of stopping")

    def __post_init__(self):
        if self.hold_max_s < self.hold_min_s:
            raise SettingsError("hold_max_s", f"{self.hold_max_s} s is below hold_min_s = {self.hold_min_s} s")


def generate(signal: str, n: int, T: float, s: PlaybackSettings, rng: random.Random) -> np.ndarray:
    if signal == "zero":
        return np.zeros(n)
    if signal == "constant":
        return np.full(n, s.amplitude_V)
    if signal == "sine":
        return s.amplitude_V * np.sin(2 * math.pi * s.frequency_hz * T * np.arange(n))
    if signal == "steps":
        out = np.empty(n)
        i, sign = 0, 1.0
        while i < n:
            hold = max(1, round(rng.uniform(s.hold_min_s, s.hold_max_s) / T))
            out[i:i + hold] = sign * rng.uniform(s.min_V, s.amplitude_V)
            sign = -sign
            i += hold
        return out
    raise ControllerError(f"signal {signal!r} is not allowed; allowed: steps, sine, constant, zero")


@controller
class Playback(Controller):
    """Plays a voltage sequence open loop; ``done`` at its end unless ``repeat``."""

    name = "playback"
    Settings = PlaybackSettings

    def reset(self, rig: RigInfo) -> None:
        super().reset(rig)
        s = self.settings
        names = rig.output_names
        if s.file:
            p = Path(s.file)
            if not p.is_file():
                raise ControllerError(f"playback file {p} does not exist")
            if p.suffix == ".npy":
                seq = np.load(p)
            else:
                try:
                    seq = np.loadtxt(p, delimiter=",", ndmin=2)
                except ValueError:
                    seq = np.loadtxt(p, delimiter=",", ndmin=2, skiprows=1)
            seq = np.atleast_2d(seq.astype(float))
            if seq.ndim != 2 or seq.shape[1] != len(names):
                raise ControllerError(f"playback file {p}: {seq.shape[1] if seq.ndim == 2 else '?'} columns, the rig has "
                                      f"{len(names)} outputs ({', '.join(names)})")
        else:
            outs = s.outputs or list(names)
            bad = [o for o in outs if o not in names]
            if bad:
                raise ControllerError(f"outputs {bad}: this rig's outputs are {', '.join(names)}")
            n = max(1, round(s.duration_s / rig.sample_period_s))
            rng = random.Random(s.seed)
            seq = np.zeros((n, len(names)))
            for j, o in enumerate(names):
                if o in outs:
                    seq[:, j] = generate(s.signal, n, rig.sample_period_s, s, rng)
        if not np.all(np.isfinite(seq)):
            raise ControllerError("the playback sequence holds non-finite values")
        self.seq = seq
        self.i = 0

    def step(self, sample: Sample) -> list[float]:
        if self.i >= len(self.seq):
            if not self.settings.repeat:
                self.done = True
                return [0.0] * self.seq.shape[1]
            self.i = 0
        u = self.seq[self.i].tolist()
        self.i += 1
        return u


@dataclass(frozen=True)
class PidSettings:
    """Per-axis PID on position: ``setpoints_mm`` (axis -> mm; default: hold where it starts),
    optional sinusoidal tracking ``amplitude_mm`` at ``frequency_hz`` around the set point (its
    amplitude rising over ``soft_start_s``, at the start and after a reset: no velocity step),
    gains ``kp`` (V/mm), ``ki`` (V/(mm s)), ``kd`` (V s/mm), output limit ``limit_V``; the
    integrator stops while the output saturates (anti-windup). Everything uses the samples' own
    time: the integral a skipped slot's longer step, the error the set point of the sample each
    position was measured at (a late answer's old position against the set point then). The
    derivative is ``kd`` times the set point's rate (exact) less the axis' velocity, the
    least-squares slope of its last ``velocity_window`` positions against their samples: a node
    that answers a sample late, then catches up, moves one point of the fit, not the whole slope
    (a difference of two samples made that a ``kd v`` kick, 3 V at 6 mm/s). The slope is centred
    (W - 1) / 2 samples back: 3.5 ms at the default 8, the D action's delay (24 degrees at the
    kp/kd corner, 19 Hz); ``velocity_window = 2`` is the two-sample difference. After a reset the
    controller holds its ``setpoints_mm`` (or, without them, where the axes are then) and its
    integrator starts from the output applied (tracking, as a PLC's PID does: the first command is
    what the DAC holds), and takes the D term's ``kd v`` when the slope's first value comes (a
    moving axis: no step then either)."""

    setpoints_mm: dict = setting({}, unit="mm", doc="axis -> set point (default: hold where it starts)")
    amplitude_mm: float = setting(0.0, unit="mm", minval=0.0, maxval=1000.0, doc="sine tracking amplitude")
    frequency_hz: float = setting(0.5, unit="Hz", minval=0.0, maxval=500.0, doc="sine tracking frequency")
    kp: float = setting(60.0, unit="V/mm", minval=0.0, maxval=1e5, doc="proportional gain")
    ki: float = setting(600.0, unit="V/(mm s)", minval=0.0, maxval=1e7, doc="integral gain")
    kd: float = setting(0.5, unit="V s/mm", minval=0.0, maxval=1e3, doc="derivative gain")
    soft_start_s: float = setting(0.25, unit="s", minval=0.0, maxval=600.0,
                                  doc="the sine's amplitude rises from 0 over this time (raised cosine; 0: at once)")
    velocity_window: int = setting(8, unit="samples", minval=2, maxval=50,
                                   doc="positions the velocity's least-squares slope is taken over")
    limit_V: float = setting(10.0, unit="V", above=0.0, maxval=10.0, doc="output saturation")


@controller
class Pid(Controller):
    """Per-axis PID on position with anti-windup (hold a set point or track a sine)"""

    name = "pid"
    Settings = PidSettings

    def reset(self, rig: RigInfo) -> None:
        super().reset(rig)
        self.axes = []
        sig = set(rig.signal_names)
        for o in rig.output_names:
            a = axis_of(o)
            if f"{a}_mm" not in sig:
                raise ControllerError(f"output {o} has no position input {a}_mm on rig {rig.name}")
            self.axes.append(a)
        bad = set(self.settings.setpoints_mm) - set(self.axes)
        if bad:
            raise ControllerError(f"setpoints_mm: unknown axes {sorted(bad)}; axes: {', '.join(self.axes)}")
        self.sp = None
        self.t0 = 0.0
        self.integral = [0.0] * len(self.axes)
        self.prev_e = [0.0] * len(self.axes)
        self.prev_k = None
        self.T = rig.sample_period_s
        self._track: list | None = None           # set by resume: the outputs to start from, V

    def resume(self, sample: Sample) -> None:
        """A reset released the outputs: hold where the axes are now, starting from what is applied."""
        self.reset(self.rig)
        if sample.applied is not None:
            self._track = [float(v) for v in sample.applied]

    def envelope(self, t: float) -> tuple[float, float]:
        """The sine's share of its amplitude at time ``t`` and its rate (1/s): a raised cosine from
        0 to 1 over ``soft_start_s``, so the set point starts at rest (no velocity step: kd A w
        would be a 3 V kick at 0.5 mm, 2 Hz)."""
        Ts = self.settings.soft_start_s
        if t <= 0.0:
            return (0.0, 0.0) if Ts > 0.0 else (1.0, 0.0)
        if t >= Ts:
            return 1.0, 0.0
        a = math.pi / Ts
        return 0.5 - 0.5 * math.cos(a * t), 0.5 * a * math.sin(a * t)

    def target(self, j: int, t: float) -> float:
        """The set point at time ``t`` (s since this controller's first sample: the sine starts at
        its zero crossing, where the axis is, whatever the gateway's clock says when it connects)."""
        s = self.settings
        g, _ = self.envelope(t)
        return self.sp[j] + g * s.amplitude_mm * math.sin(2 * math.pi * s.frequency_hz * t)

    def rate(self, j: int, t: float) -> float:
        """The set point's rate at time ``t``, mm/s (exact: no difference taken)."""
        s = self.settings
        w = 2 * math.pi * s.frequency_hz
        g, dg = self.envelope(t)
        return s.amplitude_mm * (dg * math.sin(w * t) + g * w * math.cos(w * t))

    def slope(self, j: int) -> float:
        """The axis' velocity, mm/s: the least-squares slope of its last ``velocity_window``
        positions against the samples they were measured at (a late answer at its own time)."""
        ks, xs = self.hist_k[j], self.hist_x[j]
        n = len(ks)
        if n < 2:
            return 0.0
        km = sum(ks) / n
        xm = sum(xs) / n
        num = den = 0.0
        for a, b in zip(ks, xs):
            num += (a - km) * (b - xm)
            den += (a - km) * (a - km)
        return num / (den * self.T)

    def step(self, sample: Sample) -> list[float]:
        s = self.settings
        if self.sp is None:
            self._start(sample)
        elif sample.k < self.prev_k:                     # a gateway that started again: so does the PID
            self._start(sample)
        dt = (sample.k - self.prev_k) * self.T if sample.k > self.prev_k else self.T   # (skipped slots: longer)
        self.prev_k = sample.k
        u = []
        t = sample.t - self.t0
        for j, a in enumerate(self.axes):
            name = f"{a}_mm"
            age = sample.age(name)
            x = sample[name]
            if age is None or x != x:                    # never measured (NaN): nothing to act on
                u.append(self._track_or_zero(j))
                continue
            if self.sp[j] != self.sp[j]:                 # the set point "where it is": its first position
                self.sp[j] = x
            km = sample.k - age                          # the sample the position was measured at
            ks = self.hist_k[j]
            if not ks or km > ks[-1]:                    # a new position (a repeated one is no news)
                ks.append(km)                            # (deques of velocity_window: the oldest goes)
                self.hist_x[j].append(x)
            tm = t - age * self.T
            e = self.target(j, tm) - x                   # the error when the position was measured
            slope = self.slope(j)
            if self._absorb[j] and len(ks) >= 2:         # the slope's first value, after a tracked start:
                self._absorb[j] = False                  # the integrator takes its kd v (bumpless)
                if s.ki > 0 and math.isfinite(slope):
                    self.integral[j] += s.kd * slope / s.ki
            v = s.kp * e + s.ki * self.integral[j] + s.kd * (self.rate(j, tm) - slope)
            if v != v:                                   # (never clamp a NaN to +limit_V)
                u.append(self._track_or_zero(j))
                continue
            if -s.limit_V < v < s.limit_V:
                self.integral[j] += e * dt
            u.append(max(-s.limit_V, min(s.limit_V, v)))
        return u

    def _track_or_zero(self, j: int) -> float:
        """The command of an axis whose position never came: the output it was started from, or 0 V."""
        return self._held[j] if self._held is not None else 0.0

    def _start(self, sample: Sample) -> None:
        """The first sample (or the first after a reset): the set points, the position history,
        and with a tracked output the integrator that makes the first command equal it."""
        s = self.settings
        self.t0 = sample.t
        self.prev_k = sample.k - 1
        self.sp = [float(s.setpoints_mm.get(a, sample[f"{a}_mm"])) for a in self.axes]
        W = s.velocity_window
        self.hist_k = [deque(maxlen=W) for a in self.axes]     # no slope until two positions came
        self.hist_x = [deque(maxlen=W) for a in self.axes]
        self._held = list(self._track) if self._track is not None else None
        # started from a tracked output, the D term's slope (0 until two positions came) would step
        # the command by -kd v when it first comes: an axis still moving at a reset (1.3 mm/s: 0.67 V)
        self._absorb = [self._track is not None] * len(self.axes)
        if self._track is not None and s.ki > 0:
            out = dict(zip(self.rig.output_names, self._track))
            for j, (o, a) in enumerate(zip(self.rig.output_names, self.axes)):
                tm = -(sample.age(f"{a}_mm") or 0) * self.T
                e = self.target(j, tm) - sample[f"{a}_mm"]
                if e == e:
                    self.integral[j] = (out[o] - s.kp * e - s.kd * self.rate(j, tm)) / s.ki
        self._track = None


@dataclass(frozen=True)
class ForceHoldSettings:
    """Build the extrusion force to ``target_N`` and hold it: ``u = u_ff + kp_V_per_N (target_N - F)``,
    clamped to ``limit_V``, with the feedforward ``u_ff = ram_mm_s / gain_mm_s_per_V`` of the
    extrusion speed that holds the target (default 0: the P term alone). The force control of a
    dash start (Deuser et al.'s HGTC uses it at start, stop and bubbles); ``input`` names the force
    signal (N), the one output is the ram's."""

    target_N: float = setting(600.0, unit="N", minval=0.0, maxval=1e5, doc="the force to build and hold")
    kp_V_per_N: float = setting(0.02, unit="V/N", minval=0.0, maxval=10.0, doc="proportional gain on force")
    ram_mm_s: float = setting(0.0, unit="mm/s", minval=-100.0, maxval=100.0, doc="feedforward extrusion speed")
    gain_mm_s_per_V: float = setting(0.333, unit="mm/s/V", above=0.0, maxval=1000.0, doc="the ram drive's gain")
    limit_V: float = setting(10.0, unit="V", above=0.0, maxval=10.0, doc="output saturation")
    input: str = setting("force_N", doc="the force signal")


@controller
class ForceHold(Controller):
    """Builds the extrusion force to a target and holds it (P on force with a feedforward)"""

    name = "force"
    Settings = ForceHoldSettings

    def reset(self, rig: RigInfo) -> None:
        super().reset(rig)
        s = self.settings
        if s.input not in rig.signal_names:
            raise ControllerError(f"input {s.input!r}: rig {rig.name} has no such signal; signals: {', '.join(rig.signal_names)}")
        if len(rig.output_names) != 1:
            raise ControllerError(f"force control drives one output (the ram); rig {rig.name} has {', '.join(rig.output_names)}")
        self.u_ff = s.ram_mm_s / s.gain_mm_s_per_V

    def step(self, sample: Sample) -> list[float]:
        s = self.settings
        u = self.u_ff + s.kp_V_per_N * (s.target_N - sample[s.input])
        return [max(-s.limit_V, min(s.limit_V, u))]


