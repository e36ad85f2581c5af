"""The papers' experiments through the gateway: each registered in :mod:`experiments` with
``@experiment`` by verb and name (``hil run NAME --help``); its command line (imported only when
one runs) reads the words after the verb. ``hil regress`` runs the HIL regression suites
(:mod:`experiments.regress`)."""
from __future__ import annotations

from experiments.registry import VERBS

from ..command import hand_over

#: the experiments' verbs with a module of their own here (their other names are built-in commands)
OWN_MODULE = ("bench", "identify")

for _verb, _help in VERBS.items():
    if _verb not in OWN_MODULE:
        hand_over(_verb, f"{_help} (hil {_verb} --help: the experiments)", "experiments.__main__:main", (_verb,))
hand_over("regress", "the HIL regression suites against a rig: report.md and junit.xml (hil regress --help)",
          "experiments.__main__:main", ("regress",))
