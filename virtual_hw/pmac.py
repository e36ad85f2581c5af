"""A virtual Delta Tau PMAC running a dash-line program (Paper III's test pieces).

For each dash: extrude on with the ram-velocity reference, dwell with the table still while the
paste starts, move the table at the set feed over the dash length, extrude off, travel on at the
travel feed (to the next dash, and past the last one, so a sensor behind the nozzle sees every
dash whole). The program is a fixed schedule of segments, so the table position and the signals
are exact functions of time (the table follows its feed command exactly: the gantry is not
simulated).

**Starting.** The program waits in IDLE until it is started: by a ``PMAC_START`` frame whose
``run`` differs from the last one seen (the gateway sends it when a run starts, ``hil pmac start``
asks for it), as the real PMAC starts on its program-start input. A rig without a
``pmac_start`` output starts it at the first SYNC instead. It runs once, ends in DONE, and
starts again from the beginning on the next start, the table moving on from where it stopped,
the dashes counted on.
"""
from __future__ import annotations

from dataclasses import dataclass

from drivers.pmac import PROGRAM_STATES
from hilconf import setting

IDLE, RUNNING, DWELL, DONE, FAULT = (PROGRAM_STATES.index(s) for s in ("IDLE", "RUNNING", "DWELL", "DONE", "FAULT"))

#: FEF gantry limit, mm/s.
MAX_TABLE_MM_S = 25.4


@dataclass(frozen=True)
class DashProgram:
    """Defaults: Paper III's runs: 0.01 mm/s ram, 16.9 mm/s feed, 70 ms dwell (Gypsum)."""

    dashes: int = setting(3, minval=1, maxval=1000)
    dash_length_mm: float = setting(20.0, unit="mm", above=0.0, maxval=1000.0)
    feed_mm_s: float = setting(16.9, unit="mm/s", above=0.0, maxval=MAX_TABLE_MM_S, doc="table feed while extruding")
    gap_mm: float = setting(10.0, unit="mm", minval=0.0, maxval=1000.0, doc="travel between dashes")
    travel_mm_s: float = setting(25.4, unit="mm/s", above=0.0, maxval=MAX_TABLE_MM_S, doc="table feed between dashes")
    ram_velocity_mm_s: float = setting(0.01, unit="mm/s", above=0.0, maxval=3.33, doc="the ram-velocity reference")
    dwell_s: float = setting(0.07, unit="s", minval=0.0, maxval=60.0, doc="extruding at rest before each dash")
    start_delay_s: float = setting(0.5, unit="s", minval=0.0, maxval=3600.0)
    end_delay_s: float = setting(0.5, unit="s", minval=0.0, maxval=3600.0)

    def segments(self) -> list[tuple[float, float, int, float, bool, float, int]]:
        """(t_start, t_end, state, feed mm/s, extrude, s_start mm, dash index), from the start."""
        segs, t, s = [], 0.0, 0.0
        segs.append((t, t + self.start_delay_s, IDLE, 0.0, False, s, -1))
        t += self.start_delay_s
        for i in range(self.dashes):
            segs.append((t, t + self.dwell_s, DWELL, 0.0, True, s, i))
            t += self.dwell_s
            dur = self.dash_length_mm / self.feed_mm_s
            segs.append((t, t + dur, RUNNING, self.feed_mm_s, True, s, i))
            t += dur
            s += self.dash_length_mm
            if self.gap_mm > 0:
                dur = self.gap_mm / self.travel_mm_s
                segs.append((t, t + dur, RUNNING, self.travel_mm_s, False, s, i))
                t += dur
                s += self.gap_mm
        segs.append((t, t + self.end_delay_s, RUNNING, 0.0, False, s, self.dashes - 1))
        t += self.end_delay_s
        segs.append((t, float("inf"), DONE, 0.0, False, s, self.dashes - 1))
        return segs

    @property
    def duration_s(self) -> float:
        return self.segments()[-1][0]


class VirtualPmac:
    """The program's signals at the present time; :meth:`advance` moves time on by one period.

    ``t_s`` is the time since the program started, ``s_mm`` the table's position along the path
    (from the device's start: runs continue along it), ``dash`` the dash number counted over all
    runs (-1 before the first)."""

    def __init__(self, program: DashProgram, period_s: float = 1e-3, autostart: bool = False):
        self.program = program
        self.T = period_s
        self._segs = program.segments()
        self.runs = 0
        self._s_base = 0.0              # path position where this run started, mm
        self._dash_base = 0             # dashes of the runs before this one
        self.state, self.feed_mm_s, self.extrude = IDLE, 0.0, False
        self.s_mm, self.dash, self.ram_ref_mm_s, self.t_s = 0.0, -1, 0.0, 0.0
        self._running = False
        if autostart:
            self.start()

    def start(self) -> None:
        """Start the program from its beginning now (also after DONE: it runs again)."""
        if self.runs:
            self._s_base = self.s_mm
            self._dash_base += self.program.dashes
        self.runs += 1
        self._running = True
        self._i = 0
        self.t_s = 0.0
        self._update()

    def _update(self) -> None:
        while self.t_s >= self._segs[self._i][1] - 1e-12:
            self._i += 1
        t0, _, self.state, self.feed_mm_s, self.extrude, s0, dash = self._segs[self._i]
        self.s_mm = self._s_base + s0 + self.feed_mm_s * (self.t_s - t0)
        self.dash = self._dash_base + dash if dash >= 0 else self._dash_base - 1
        self.ram_ref_mm_s = self.program.ram_velocity_mm_s if self.extrude else 0.0

    def advance(self) -> None:
        if self._running:
            self.t_s += self.T
            self._update()

    @property
    def done(self) -> bool:
        return self.state == DONE
