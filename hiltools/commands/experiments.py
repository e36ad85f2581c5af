"""The papers' experiments through the gateway: each registered in :mod:`experiments` with
``@experiment`` by verb and name (``hil run NAME --help``); its own command line reads the words
after the verb. ``hil regress`` runs the HIL regression suites (:mod:`experiments.regress`)."""
from __future__ import annotations

from experiments.__main__ import main as experiments_main
from experiments.registry import VERBS

from ..command import command


def _hand_over(verb: str):
    def run(argv: list[str]) -> int:
        return experiments_main([verb, *argv])
    return run


for _verb in ("run", "report", "demo", "build"):       # (bench and identify NAME: in bench.py, identify.py)
    command(_verb, f"{VERBS[_verb]} (hil {_verb} --help: the experiments)", raw=True)(_hand_over(_verb))
command("regress", "the HIL regression suites against a rig: report.md and junit.xml (hil regress --help)",
        raw=True)(_hand_over("regress"))
