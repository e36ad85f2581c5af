"""A new interlock is one module and one registration: a lab's ``excursion`` interlock
(``tests/data/labsafety``, outside the gateway package) joins the supervisor with nothing of the
gateway edited: its settings checked at load, its fault latched with its own bit of the record's
faults word, held, kept and cleared by a reset through the same hooks as the built-in ones."""
import sys
from pathlib import Path

import pytest

from drivers.errors import ConfigError
from gateway.safety import FAULT_BITS, INTERLOCKS

from .test_safety import feed, supervised


#: the rig's resettable kinds, the lab's added (a kind the rig does not list stays latched)
RESETTABLE = 'safety.resettable=["watchdog", "stale_sensor", "speed_limit", "soft_limit", "bus_intrusion", "excursion"]'

#: the tests place the axis at positions (40 mm/s apart): the rig's speed limit lifted out of the way
NO_SPEED_LIMIT = "safety.table_speed.max_mm_s=10000"


def rig_with_band(tmp_path, table: str = 'kind = "excursion"\ninput = "x"\nmax_mm = 0.5\n') -> str:
    """cnc-virtual with a ``[safety.band]`` table (a lab's rig file)."""
    from gateway.config import rig_path
    p = tmp_path / "lab-cnc.toml"
    p.write_text(rig_path("cnc-virtual").read_text() + "\n[safety.band]\n" + table)
    return str(p)


@pytest.fixture
def excursion(monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "data"))
    import labsafety.excursion  # noqa: F401 - registers the interlock
    yield
    INTERLOCKS.pop("excursion", None)                # (the registry is the process's: leave it as found)
    FAULT_BITS.pop("excursion", None)
    sys.modules.pop("labsafety.excursion", None)


def test_a_labs_interlock_latches_holds_and_resets_like_a_built_in(schema, excursion, tmp_path):
    sup, ds = supervised(schema, rig_with_band(tmp_path), RESETTABLE, NO_SPEED_LIMIT)
    assert FAULT_BITS["excursion"] == 1 << 11        # after the eleven built-in kinds, whose bits never move
    for k in range(10):
        feed(ds, k, x=1.0 + 0.04 * k)
        assert sup.check(k, [2.0, 1.0]) == [2.0, 1.0]
    feed(ds, 13, x=1.6)
    assert sup.check(13, [2.0, 1.0]) == [0.0, 0.0]   # every output safe (its default outputs: all)
    assert list(sup.latched) == ["excursion"] and sup.faults_word == FAULT_BITS["excursion"]
    assert "x 0.600 mm from its start" in sup.latched["excursion"].detail
    res = sup.reset(14)
    assert res["cleared"] == [] and res["kept"]["excursion"] == "x still 0.600 mm out"
    feed(ds, 15, x=1.2)
    assert sup.reset(15)["cleared"] == ["excursion"] and sup.take_resumed(16)
    feed(ds, 16, x=1.2)
    assert sup.check(16, [0.1, 0.0]) == [0.1, 0.0] and sup.faults_word == 0
    sup, ds = supervised(schema, rig_with_band(tmp_path))               # the rig's own resettable list
    feed(ds, 0, x=1.0)
    sup.check(0, [0.0, 0.0])
    feed(ds, 1, x=2.0)
    sup.check(1, [0.0, 0.0])
    feed(ds, 2, x=1.0)
    assert sup.reset(2)["kept"] == {"excursion": "this rig does not allow it to be cleared"}


def test_its_settings_are_checked_at_load(schema, excursion, tmp_path):
    with pytest.raises(ConfigError, match=r"safety\.band\.input.*'u_x' is not a encoder input"):
        supervised(schema, rig_with_band(tmp_path, 'kind = "excursion"\ninput = "u_x"\nmax_mm = 1\n'))
    with pytest.raises(ConfigError, match=r"safety\.band\.max_mm"):
        supervised(schema, rig_with_band(tmp_path), "safety.band.max_mm=-1")


def test_without_its_module_the_kind_is_refused_with_the_known_ones(schema, tmp_path):
    with pytest.raises(ConfigError, match=r"safety\.band\.kind.*watchdog"):
        supervised(schema, rig_with_band(tmp_path))


def test_an_interlock_must_latch_a_fault_kind_of_its_own():
    from gateway.safety import Interlock, interlock
    from gateway.safety.watchdog import WatchdogSettings
    for fault, match in (("reset", "routine event kind"), ("watchdog", "Watchdog's fault kind already"),
                         ("x" * 25, "at most 24"), ("", "must name the fault kind")):
        cls = type("Bad", (Interlock,), {"fault": fault})
        with pytest.raises((ValueError, TypeError), match=match):
            interlock("bad", WatchdogSettings)(cls)
    assert "bad" not in INTERLOCKS
