"""The virtual FEF extruder with its PMAC: ram drive and encoder, paste, bubbles, load cell, bead.

Nodes: ``FEF_RAM`` (node 3: ram motor encoder and the amplifier DAC), ``FEF_LC`` (node 4: the
load-cell ADC), ``PMAC_IO`` (node 5: the PMAC's analog feed and ram-velocity references, the
extrude bit, and its program-start input) and, when the rig has a ``line_profile`` driver,
``LINE_SENSOR`` (node 6, virtual only: the width of the deposited line ``offset_mm`` behind the
nozzle, read from the bead this device lays down; a real rig would have a laser profilometer or a
camera there).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.pmac import PROGRAM_STATES
from drivers.schema import Schema

from hilconf import setting

from .cnc import DAC_LIMIT_V, _wrap32
from .extruder import Bead, Extruder, ExtruderParams
from .pmac import DashProgram, VirtualPmac


@dataclass(frozen=True)
class LineSensorParams:
    """``[devices.line_sensor]``: where the virtual line-profile sensor looks."""

    offset_mm: float = setting(3.0, unit="mm", above=0.0, maxval=100.0,
                               doc="distance behind the nozzle along the path (the line there is finished)")


class LineSensor:
    """The width of the line under a point ``offset_mm`` behind the nozzle, from the bead's bins;
    ``s_mm`` is that point's distance from the start of the dash it lies in."""

    def __init__(self, bead: Bead, p: LineSensorParams, every_samples: int = 10):
        self.bead = bead
        self.offset = p.offset_mm
        self.every = every_samples
        self.width_mm, self.s_mm, self.dash, self.valid = 0.0, 0.0, 0, False

    def look(self, s_nozzle_mm: float) -> None:
        s = s_nozzle_mm - self.offset
        b = self.bead
        for d in range(len(b.dashes) - 1, -1, -1):          # the latest dash that starts before s
            dash = b.dashes[d]
            if dash["start_mm"] <= s:
                vol = dash["volumes"].get(int(math.floor((s - dash["start_mm"]) / b.bin)), 0.0)
                self.dash, self.valid, self.s_mm = d, vol > 0.0, s - dash["start_mm"]
                self.width_mm = math.sqrt(4.0 * vol / (math.pi * b.bin)) if vol > 0 else 0.0
                return
        self.width_mm, self.valid, self.s_mm = 0.0, False, 0.0


@dataclass(frozen=True)
class FefScales:
    """The rig's sensor scales, from its driver tables (the same numbers the gateway uses)."""

    ram_resolution_mm: float = 2.5e-5
    lc_gain_N_per_count: float = 7.0
    lc_offset_counts: float = 0.0
    feed_mm_s_per_count: float = 25.4 / 4095
    ram_ref_mm_s_per_count: float = 0.5 / 2047


class VirtualFef:
    machine = "fef"

    def __init__(self, p: ExtruderParams, program: DashProgram, scales: FefScales, schema: Schema,
                 period_s: float = 1e-3, start_frame: bool = False, line_sensor: LineSensorParams | None = None,
                 line_every_samples: int = 10):
        """``start_frame``: the PMAC program waits for ``PMAC_START`` (else it starts at the first
        SYNC); ``line_sensor``: the LINE_SENSOR node is on the bus."""
        self.p = p
        self.T = period_s
        self.extruder = Extruder(p, period_s)
        self.pmac = VirtualPmac(program, period_s, autostart=not start_frame)
        self.bead = Bead(p.nozzle_diameter_mm, p.bead_bin_mm)
        self.command_messages = ("RAM_DAC", "PMAC_START") if start_frame else ("RAM_DAC",)
        self.node_names = ("FEF_RAM", "FEF_LC", "PMAC_IO") + (("LINE_SENSOR",) if line_sensor else ())
        self._last_run = 0
        self.sensor = LineSensor(self.bead, line_sensor, line_every_samples) if line_sensor else None
        self._k = 0                      # periods stepped = the SYNC answered (for the periodic sensor)
        self._lp = schema.message("LINE_PROFILE") if line_sensor else None
        self.sc = scales
        self.u = 0.0
        self._enc = schema.message("RAM_ENCODER")
        self._lc = schema.message("LOAD_CELL")
        self._pm = schema.message("PMAC_FEED")
        lc = self._lc.signal("raw")
        self._lc_lo, self._lc_hi = lc.raw_lo, lc.raw_hi
        self._dash = -1

    @property
    def t_s(self) -> float:
        return self.extruder.t_s

    def apply_command(self, message: str, values: tuple) -> None:
        if message == "PMAC_START":
            if values[0] != self._last_run:          # a new run number: start (repeats are ignored)
                self._last_run = values[0]
                self.pmac.start()
            return
        self.u = min(DAC_LIMIT_V, max(-DAC_LIMIT_V, values[0]))

    def step(self) -> None:
        pm = self.pmac
        if pm.extrude and pm.dash != self._dash:      # a new dash starts (extrude on)
            self._dash = pm.dash
            self.bead.start_dash(pm.s_mm)
        elif not pm.extrude and self._dash >= 0:
            self.bead.extrude_off(pm.s_mm)
        s0 = pm.s_mm
        self.extruder.step(self.u)
        self.bead.deposit(s0, self.extruder.flow_mm3_s * self.T, s0 + pm.feed_mm_s * self.T)
        pm.advance()
        self._k += 1
        ls = self.sensor
        if ls is not None and self._k % ls.every == 0:     # only when it reports (measurements)
            ls.look(pm.s_mm)

    def measurements(self) -> list[tuple[int, bytes]]:
        sc, pm = self.sc, self.pmac
        ram = _wrap32(math.floor(self.extruder.ram.x_mm / sc.ram_resolution_mm))
        raw = round(self.extruder.load_cell_reading_N() / sc.lc_gain_N_per_count + sc.lc_offset_counts)
        raw = max(self._lc_lo, min(self._lc_hi, raw))            # the ADC saturates
        feed = max(0, min(4095, round(pm.feed_mm_s / sc.feed_mm_s_per_count)))
        ref = max(-2048, min(2047, round(pm.ram_ref_mm_s / sc.ram_ref_mm_s_per_count)))
        out = [
            (self._enc.frame_id, self._enc.encode_raw((ram,))),
            (self._lc.frame_id, self._lc.encode_raw((raw,))),
            (self._pm.frame_id, self._pm.encode_raw((feed, ref, int(pm.extrude), pm.state))),
        ]
        ls = self.sensor
        if ls is not None and self._k % ls.every == 0:
            w = min(4095, round(ls.width_mm * 1e3))
            out.append((self._lp.frame_id, self._lp.encode_raw((w, min(65535, round(ls.s_mm * 100)), ls.dash & 7,
                                                                int(ls.valid)))))
        return out

    def status(self) -> dict:
        e = self.extruder
        return {"t_s": e.t_s, "force_N": e.force_N, "ram_mm": e.ram.x_mm, "ram_mm_s": e.ram.v_mm_s,
                "air_layer_mm": e.l_mm, "flow_mm3_s": e.flow_mm3_s, "u_V": self.u,
                "pmac_state": PROGRAM_STATES[self.pmac.state], "pmac_runs": self.pmac.runs, "dash": self.pmac.dash,
                "table_mm": self.pmac.s_mm,
                "bubbles": [list(b) for b in e.bubbles_released], "bead": self.bead.summary()}
