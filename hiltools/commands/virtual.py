"""``hil virtual``: a virtual rig's device nodes on its bus (the virtual devices' own command line,
:mod:`virtual_hw.__main__`, imported only when it runs)."""
from __future__ import annotations

from ..command import hand_over

hand_over("virtual", "serve a virtual rig: hil virtual cnc|fef --rig RIG", "virtual_hw.__main__:main")
