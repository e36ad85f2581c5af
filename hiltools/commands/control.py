"""``hil control``: a controller process against the gateway (the controllers' own command line,
:mod:`controllers.__main__`, imported only when it runs: listing the verb loads no controller)."""
from __future__ import annotations

from ..command import hand_over

hand_over("control", "run a controller: hil control NAME --rig RIG (hil control NAME --help: its settings; "
                     "hil control new NAME: a lab's own)", "controllers.__main__:main")
