"""The controllers a ``hil control NAME`` can run, by name.

A new controller is one new module in this package with one ``@controller`` on its class (whose
``name`` is the command-line name): :func:`discover` imports every module of the package once,
so the command line, ``--help`` and the tests find it with nothing else edited. A lab's
controller in its own package is found by an entry point of group ``hil.controllers``
(:data:`ENTRY_POINTS`; docs/tutorial-controller.md, ``hil control new``). A module that
needs a heavy library (torch, CasADi) imports it inside the controller, not at module level, so
listing the controllers stays cheap.
"""
from __future__ import annotations

from hilconf import Registry

CONTROLLERS = Registry("controller")

#: the entry-point group of controllers in other packages: ``name = "module:Class"``
ENTRY_POINTS = "hil.controllers"


def controller(cls):
    """Class decorator: register ``cls`` under ``cls.name``."""
    CONTROLLERS.add(cls.name, cls)
    return cls


def discover() -> Registry:
    """Import every module of :mod:`controllers` (once) so each registers its controllers, then add
    the installed packages' controllers (entry points of :data:`ENTRY_POINTS`, imported when used)."""
    CONTROLLERS.discover("controllers", ("__main__", "registry", "runner", "scaffold"))
    return CONTROLLERS.entry_points(ENTRY_POINTS)
