"""``python -m hiltools ...`` is ``hil ...``."""
from hilconf.signals import run_main

from .command import main

run_main(main)
