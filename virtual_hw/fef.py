"""The virtual FEF extruder with its PMAC: ram drive and encoder, paste, bubbles, load cell, bead.

Nodes: ``FEF_RAM`` (node 3: ram motor encoder and the amplifier DAC), ``FEF_LC`` (node 4: the
load-cell ADC) and ``PMAC_IO`` (node 5: the PMAC's analog feed and ram-velocity references and the
extrude bit).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.pmac import PROGRAM_STATES
from drivers.schema import Schema

from .cnc import DAC_LIMIT_V, _wrap32
from .extruder import Bead, Extruder, ExtruderParams
from .pmac import DashProgram, VirtualPmac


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
    command_messages = ("RAM_DAC",)
    node_names = ("FEF_RAM", "FEF_LC", "PMAC_IO")

    def __init__(self, p: ExtruderParams, program: DashProgram, scales: FefScales, schema: Schema,
                 period_s: float = 1e-3):
        self.p = p
        self.T = period_s
        self.extruder = Extruder(p, period_s)
        self.pmac = VirtualPmac(program, period_s)
        self.bead = Bead(p.nozzle_diameter_mm, p.bead_bin_mm)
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
        self.u = min(DAC_LIMIT_V, max(-DAC_LIMIT_V, values[0]))

    def step(self) -> None:
        pm = self.pmac
        if pm.extrude and pm.dash != self._dash:      # a new dash starts (extrude on)
            self._dash = pm.dash
            self.bead.start_dash(pm.s_mm)
        s_mid = pm.s_mm + 0.5 * pm.feed_mm_s * self.T
        self.extruder.step(self.u)
        self.bead.deposit(s_mid, self.extruder.flow_mm3_s * self.T)
        pm.advance()

    def measurements(self) -> list[tuple[int, bytes]]:
        sc, pm = self.sc, self.pmac
        ram = _wrap32(math.floor(self.extruder.ram.x_mm / sc.ram_resolution_mm))
        raw = round(self.extruder.load_cell_reading_N() / sc.lc_gain_N_per_count + sc.lc_offset_counts)
        raw = max(self._lc_lo, min(self._lc_hi, raw))            # the ADC saturates
        feed = max(0, min(4095, round(pm.feed_mm_s / sc.feed_mm_s_per_count)))
        ref = max(-2048, min(2047, round(pm.ram_ref_mm_s / sc.ram_ref_mm_s_per_count)))
        return [
            (self._enc.frame_id, self._enc.encode_raw((ram,))),
            (self._lc.frame_id, self._lc.encode_raw((raw,))),
            (self._pm.frame_id, self._pm.encode_raw((feed, ref, int(pm.extrude), pm.state))),
        ]

    def status(self) -> dict:
        e = self.extruder
        return {"t_s": e.t_s, "force_N": e.force_N, "ram_mm": e.ram.x_mm, "ram_mm_s": e.ram.v_mm_s,
                "air_layer_mm": e.l_mm, "flow_mm3_s": e.flow_mm3_s, "u_V": self.u,
                "pmac_state": PROGRAM_STATES[self.pmac.state], "dash": self.pmac.dash, "table_mm": self.pmac.s_mm,
                "bubbles": [list(b) for b in e.bubbles_released], "bead": self.bead.summary()}
