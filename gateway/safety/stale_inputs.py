"""``stale_inputs``: an input silent for its driver's ``stale_after_samples`` puts the outputs it
feeds safe; an input that comes back elsewhere (a restarted device) latches it too. Every rig has one."""
from __future__ import annotations

from dataclasses import dataclass, replace

from drivers.errors import ConfigError
from hilconf import setting

from .base import Interlock, RigIO, at, interlock


@dataclass(frozen=True)
class StaleInputsSettings:
    """An input silent for its driver's ``stale_after_samples`` puts the outputs it feeds safe."""

    feeds: dict = setting({}, doc="input driver -> [the outputs it feeds]")

    def check(self, io: RigIO, path: str) -> "StaleInputsSettings":
        feeds = {}
        for name, outs in self.feeds.items():
            key = f"{at(path, 'feeds')}.{name}"
            if name not in io.inputs:
                raise ConfigError(key, f"no input driver {name!r}; inputs: {', '.join(io.inputs)}")
            if not isinstance(outs, list) or not outs or any(o not in io.outputs for o in outs):
                raise ConfigError(key, f"expected a list of outputs from {', '.join(io.outputs)}, got {outs!r}")
            feeds[name] = tuple(outs)
        return replace(self, feeds=feeds)


@interlock("stale_inputs", StaleInputsSettings)
class StaleInputs(Interlock):
    fault = "stale_sensor"
    always = True

    def __init__(self, name, settings, sup):
        super().__init__(name, settings, sup)
        self._watch = [(n, sup.inputs[n], settings.feeds[n]) for n in settings.feeds]

    def check(self, k: int) -> None:
        silent, waiting = self.sup.silent, self.sup.waiting
        for name, drv, outs in self._watch:
            if silent[name] >= drv.stale_after_samples and name not in waiting:   # (not heard yet: held, no fault)
                self.sup.latch(k, self, name, f"{name} ({drv.message}) silent for {silent[name]} samples "
                                              f"(limit {drv.stale_after_samples})", outs)

    def still_present(self, f, k):
        drv = self.sup.inputs[f.source]
        if self.sup.silent[f.source] >= drv.stale_after_samples:
            return f"{f.source} is still silent"
        return None

    def cleared(self, f, k: int) -> None:
        self.sup.untrusted.discard(f.source)

    def input_jumped(self, k: int, name: str, detail: str, outputs) -> None:
        self.sup.latch(k, self, name, detail, outputs)
