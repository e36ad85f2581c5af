"""``unclean_restart``: the gateway before this one on the rig did not end cleanly. Every rig has one.

A lab PC runs the gateway as a service that systemd restarts on a failure (a crash, a kill, its
watchdog). A restarted gateway must not put the rig back in motion unattended: with ``hil gateway
--state-dir DIR`` (the unit's ``StateDirectory``) the gateway leaves ``DIR/<rig>.running`` while it
runs and removes it only when it ends cleanly; one that starts and finds it latches
``unclean_restart`` at sample 0 with every output safe, until a person has looked and said ``hil
reset``. (Outputs start safe anyway, and a previous gateway's latched faults die with its process:
this fault is what carries "something went wrong" across the restart.)
"""
from __future__ import annotations

from dataclasses import dataclass

from hilconf import setting

from .base import Interlock, interlock


@dataclass(frozen=True)
class UncleanRestartSettings:
    """A gateway started after one that did not end cleanly (``--state-dir``): every output safe until a reset."""

    enabled: bool = setting(True, doc="false: a gateway restarted after a failure serves at once (its outputs "
                                      "still start safe and wait for a controller)")


@interlock("unclean_restart", UncleanRestartSettings)
class UncleanRestart(Interlock):
    fault = "unclean_restart"
    always = True

    def failed(self, k: int, what: str, detail: str) -> None:
        sup = self.sup
        if what == "restart" and self.s.enabled and "unclean_restart" not in sup.latched:
            sup.latch(k, self, "", f"{detail}: every output safe until `hil reset`", sup.outputs)
