"""The experiments ``hil run|report|demo|build|bench NAME`` can run, by verb and name.

An experiment is a class with ``verb`` (run, report, demo, build, bench), ``name``, a one-line
docstring, ``add_arguments(parser)`` and ``main(args) -> exit code``, decorated with
``@experiment``. A new one is one new module in this package and that decorator: :func:`discover`
imports every module of the package once, and ``python -m experiments`` (what the ``hil``
commands hand over to) builds its command line from the registry.
"""
from __future__ import annotations

import argparse

from hilconf import Registry

EXPERIMENTS = Registry("experiment")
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
    """Import every module of :mod:`experiments` (once) so each registers its experiments."""
    return EXPERIMENTS.discover("experiments", ("__main__", "registry"))
