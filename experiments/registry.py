"""The experiments ``hil run|report|demo|build|bench NAME`` can run, by verb and name.

An experiment is a class with ``verb`` (run, report, demo, build, bench), ``name``, a one-line
docstring, ``add_arguments(parser)`` and ``main(args) -> exit code``, decorated with
``@experiment``. A new one is one new module in this package and that decorator: :func:`discover`
imports every module of the package once, and ``python -m experiments`` (what the ``hil``
commands hand over to) builds its command line from the registry. A lab's experiment in its own
package is an entry point of group ``hil.experiments`` (:data:`ENTRY_POINTS`: any label =
``"module:Class"``), loaded by :func:`discover` and registered by its class's verb and name.
"""
from __future__ import annotations

import argparse

from hilconf import Registry, RegistryError, entry_points_of, load_entry_point

EXPERIMENTS = Registry("experiment")

#: the entry-point group of experiments in other packages: ``label = "module:Class"``
ENTRY_POINTS = "hil.experiments"
_loaded_entry_points = False
VERBS = {"run": "one run through the gateway", "report": "an experiment's cases through the gateway, as figures",
         "demo": "a short demonstration", "build": "an off-line artifact, cached by its inputs",
         "bench": "benchmarks that print JSON", "identify": "a process model identified through the gateway"}


class Experiment:
    verb = "run"
    name = ""

    def add_arguments(self, p: argparse.ArgumentParser) -> None:
        pass

    def main(self, args: argparse.Namespace) -> int:  # pragma: no cover - abstract
        raise NotImplementedError


def experiment(cls):
    """Class decorator: register ``cls`` as ``"<verb> <name>"``."""
    if cls.verb not in VERBS:
        raise ValueError(f"{cls.__name__}.verb {cls.verb!r} is not allowed; allowed: {', '.join(VERBS)}")
    EXPERIMENTS.add(f"{cls.verb} {cls.name}", cls)
    return cls


def discover() -> Registry:
    """Import every module of :mod:`experiments` (once) so each registers its experiments, then the
    installed packages' (:data:`ENTRY_POINTS`; a class whose verb and name are taken is refused)."""
    global _loaded_entry_points
    EXPERIMENTS.discover("experiments", ("__main__", "registry"))
    if not _loaded_entry_points:
        _loaded_entry_points = True
        for ep in entry_points_of(ENTRY_POINTS):
            cls = load_entry_point(ep, "experiment")
            key = f"{getattr(cls, 'verb', '?')} {getattr(cls, 'name', '?')}"
            if key in EXPERIMENTS and EXPERIMENTS.get(key) is not cls:
                raise RegistryError(f"experiment {key!r} of entry point {ep.value!r} is registered already; "
                                    "give it another name")
            if key not in EXPERIMENTS:
                experiment(cls)
    return EXPERIMENTS
