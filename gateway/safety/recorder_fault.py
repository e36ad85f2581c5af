"""``recorder``: the record cannot be written (a full disk, a failed write). Every rig has one.

The record's writer (a process, or a thread) stops at the first failed write, with every dataset
cut back to the rows written whole (:mod:`gateway.recorder`); the service hands the failure here
(:meth:`SafetySupervisor.failed`). A run whose record is lost is void for a lab, so by default
every output goes safe (``stop_outputs = true``); with ``false`` the run goes on unrecorded. Either
way the fault is latched (the gateway exits 1); with ``stop_outputs`` a reset does not clear it
(recording cannot start again in the run), without it a reset does and the run goes on unrecorded
(the samples served and not recorded are counted in the summary's ``recording``).
"""
from __future__ import annotations

from dataclasses import dataclass

from hilconf import setting

from .base import Interlock, interlock


@dataclass(frozen=True)
class RecorderSettings:
    """The record cannot be written (a full disk): latched; every output safe unless ``stop_outputs = false``."""

    stop_outputs: bool = setting(True, doc="a record that cannot be written holds every output safe (a run "
                                           "without its record is void); false: the run goes on unrecorded")


@interlock("recorder", RecorderSettings)
class RecorderFault(Interlock):
    fault = "recorder"
    always = True

    def failed(self, k: int, what: str, detail: str) -> None:
        sup = self.sup
        if what == "recorder" and "recorder" not in sup.latched:
            sup.latch(k, self, "", f"the record cannot be written: {detail}; recording stopped",
                      sup.outputs if self.s.stop_outputs else ())

    def still_present(self, f, k: int) -> str | None:
        if self.s.stop_outputs:
            return ("recording stopped and cannot start again in this run (a run without its record is void): "
                    "free space and restart the gateway, or set [safety.recorder] stop_outputs = false")
        return None
