"""The controllers a ``hil control NAME`` can run, by name.

A new controller is one new module in this package with one ``@controller`` on its class (whose
``name`` is the command-line name): :func:`discover` imports every module of the package once,
so the command line, ``--help`` and the tests find it with nothing else edited. A module that
needs a heavy library (torch, CasADi) imports it inside the controller, not at module level, so
listing the controllers stays cheap.
"""
from __future__ import annotations

from hilconf import Registry

CONTROLLERS = Registry("controller")


def controller(cls):
    """Class decorator: register ``cls`` under ``cls.name``."""
    CONTROLLERS.add(cls.name, cls)
    return cls


def discover() -> Registry:
    """Import every module of :mod:`controllers` (once) so each registers its controllers."""
    return CONTROLLERS.discover("controllers", ("__main__", "registry", "runner"))
