"""Delta Tau PMAC I/O: the analog feed-rate and ram-velocity references and the start/stop bit.

On the FEF rig the PMAC's analog outputs are read by 12-bit ADCs (as by the PXI-6025E of the
original set-up): the feed rate unipolar (0..4095 counts for 0..10 V), the ram-velocity reference
bipolar (-2048..2047 for -10..10 V). The driver turns counts into mm/s with one scale each.
"""
from __future__ import annotations

from dataclasses import dataclass

from hilconf import setting

from .base import DEFAULT_STALE_AFTER, InputDriver
from .schema import MessageCodec

#: PMAC program states carried in PMAC_FEED.program_state (the DBC's VAL_ table).
PROGRAM_STATES = ("IDLE", "RUNNING", "DWELL", "DONE", "FAULT")
#: Default scales: 10 V = 25.4 mm/s table feed (the FEF gantry's maximum), 10 V = 0.5 mm/s ram.
DEFAULT_FEED_MM_S_PER_COUNT = 25.4 / 4095
DEFAULT_RAM_REF_MM_S_PER_COUNT = 0.5 / 2047


@dataclass(frozen=True)
class PmacFeedConfig:
    """``[drivers.NAME]`` with ``kind = "pmac_feed"``.

    feed_mm_s_per_count: table feed rate per ADC count, mm/s. ram_ref_mm_s_per_count: ram-velocity
    reference per ADC count, mm/s (positive extrudes).
    """

    message: str = setting("PMAC_FEED")
    feed_mm_s_per_count: float = setting(DEFAULT_FEED_MM_S_PER_COUNT, unit="mm/s/count", above=0.0, maxval=1.0,
                                         doc="table feed rate per ADC count")
    ram_ref_mm_s_per_count: float = setting(DEFAULT_RAM_REF_MM_S_PER_COUNT, unit="mm/s/count", above=0.0, maxval=1.0,
                                            doc="ram-velocity reference per ADC count (positive extrudes)")
    stale_after_samples: int = setting(DEFAULT_STALE_AFTER, unit="samples", minval=1, maxval=10_000, doc="samples without a frame before the input is stale")




class PmacFeed(InputDriver):
    """Feed rate (mm/s), ram-velocity reference (mm/s), extrude bit and program state from PMAC_FEED.

    ``feed_saturated`` / ``ram_ref_saturated`` are set when the ADC reads full scale (the true
    reference may be larger).
    """

    kind = "pmac_feed"

    def __init__(self, name: str, cfg: PmacFeedConfig, codec: MessageCodec):
        super().__init__(name, codec, ("feed_raw", "ram_ref_raw", "extrude", "program_state"), cfg.stale_after_samples)
        self.cfg = cfg
        f, r = codec.signal("feed_raw"), codec.signal("ram_ref_raw")
        self._feed_hi = f.raw_hi
        self._ram_lo, self._ram_hi = r.raw_lo, r.raw_hi
        self.feed_mm_s = 0.0
        self.ram_ref_mm_s = 0.0
        self.extrude = False
        self.program_state = 0
        self.feed_saturated = False
        self.ram_ref_saturated = False

    @property
    def program_state_name(self) -> str:
        return PROGRAM_STATES[self.program_state] if 0 <= self.program_state < len(PROGRAM_STATES) else "?"

    def sample_signals(self) -> tuple[tuple[str, str], ...]:
        n = self.name
        return ((f"{n}_feed_mm_s", "mm/s"), (f"{n}_ram_ref_mm_s", "mm/s"), (f"{n}_extrude", "0/1"),
                (f"{n}_program_state", "IDLE=0 RUNNING=1 DWELL=2 DONE=3 FAULT=4"))

    def sample_values(self) -> tuple:
        return (self.feed_mm_s, self.ram_ref_mm_s, float(self.extrude), float(self.program_state))

    def _update(self, values: list, k: int) -> None:
        feed, ram, extrude, state = values
        self.feed_mm_s = feed * self.cfg.feed_mm_s_per_count
        self.ram_ref_mm_s = ram * self.cfg.ram_ref_mm_s_per_count
        self.extrude = bool(extrude)
        self.program_state = state
        self.feed_saturated = feed >= self._feed_hi
        self.ram_ref_saturated = ram <= self._ram_lo or ram >= self._ram_hi

    def status(self, k: int) -> dict:
        d = super().status(k)
        d.update(feed_mm_s=self.feed_mm_s, ram_ref_mm_s=self.ram_ref_mm_s, extrude=self.extrude,
                 program_state=self.program_state_name)
        return d


#: When the gateway starts the PMAC program (``[drivers.NAME] start_on``).
START_ON = ("controller", "request")


@dataclass(frozen=True)
class PmacStartConfig:
    """``[drivers.NAME]`` with ``kind = "pmac_start"``: the PMAC's program-start input.

    start_on: ``controller``: the gateway starts the program at the first sample a controller
    commands (deterministic in lockstep), and again on every ``hil pmac start``; ``request``: only on
    ``hil pmac start`` (an operator at a real rig). repeats: the start frame is sent this many
    samples in a row (the PMAC starts once per new ``run`` value; a lost frame costs one sample).
    """

    message: str = setting("PMAC_START")
    start_on: str = setting("controller", choices=START_ON, doc="what starts the program")
    repeats: int = setting(3, unit="samples", minval=1, maxval=100, doc="samples the start frame is sent in a row")


class PmacStart:
    """The program-start output. :meth:`start` counts a start; :meth:`frame` is what goes on the
    bus this sample (None when nothing is due). Not a controller output: the safety supervisor
    does not gate it (starting a program moves the table, not the ram the supervisor guards)."""

    kind = "pmac_start"

    def __init__(self, name: str, cfg: PmacStartConfig, codec: MessageCodec):
        self.name = name
        self.cfg = cfg
        self.codec = codec
        self.message = codec.name
        self.frame_id = codec.frame_id
        self.run = 0                 # starts sent (the frame's counter, modulo 256)
        self.started_k: list[int] = []
        self._due = 0
        self._data = codec.encode_raw((0,))

    def start(self, k: int) -> int:
        """Start the program (again) from sample ``k``'s commands on; returns the run number."""
        self.run += 1
        self.started_k.append(k)
        del self.started_k[:-20]
        self._data = self.codec.encode_raw((self.run & 0xFF,))
        self._due = self.cfg.repeats
        return self.run

    def frame(self) -> tuple[int, bytes] | None:
        if not self._due:
            return None
        self._due -= 1
        return self.frame_id, self._data

    def status(self) -> dict:
        return {"kind": self.kind, "message": self.message, "start_on": self.cfg.start_on, "runs": self.run,
                "started_at_k": list(self.started_k)}
