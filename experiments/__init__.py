"""HIL experiments and regression runs: the papers' cases through the gateway, and their metrics.

This package sits above the others: it starts the gateway, the virtual rig and a controller as
separate processes (through :mod:`hiltools.launch`), reads the gateway's record
(:mod:`hiltools.records`) and judges it against the reference path's geometry
(:mod:`controllers.trajectories`). It never imports ``virtual_hw`` (the drivers only for their errors
and the machines' needs).
"""
