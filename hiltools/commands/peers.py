"""The two peer processes of a run: a virtual rig's device nodes and a controller. Each package has
its own command line (``python -m virtual_hw``, ``python -m controllers``); these commands hand it
the words after their own."""
from __future__ import annotations

from controllers.__main__ import main as controllers_main
from virtual_hw.__main__ import main as virtual_main

from ..command import command


@command("virtual", "serve a virtual rig: hil virtual cnc|fef --rig RIG", raw=True)
def virtual(argv: list[str]) -> int:
    return virtual_main(argv)


@command("control", "run a controller: hil control NAME --rig RIG (hil control NAME --help: its settings; "
                    "hil control new NAME: a lab's own)", raw=True)
def control(argv: list[str]) -> int:
    return controllers_main(argv)
