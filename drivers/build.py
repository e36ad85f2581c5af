"""Build the drivers of a rig from its ``[drivers.NAME]`` tables.

Parsing (:func:`parse_drivers`) checks every value and every message/signal name against the wire
schema at load time; building (:func:`DriverSpecs.build`) makes fresh driver objects from the
checked settings, so a gateway, a test and a bench can each have their own.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from .busload import sample_load
from .config import Section
from .dac import Dac, DacBank, DacConfig
from .dispatch import FrameDispatcher
from .dynamometer import Dynamometer, DynamometerConfig
from .encoder import Encoder, EncoderConfig
from .errors import ConfigError, SchemaError
from .line_profile import LineProfile, LineProfileConfig
from .load_cell import LoadCell, LoadCellConfig
from .node_status import DEFAULT_HEARTBEAT_EVERY, NODE_NUMBERS, NodeMonitor
from .pmac import PmacFeed, PmacFeedConfig, PmacStart, PmacStartConfig
from .schema import SYNC_ID, Schema

#: kind -> (settings class, driver class)
DRIVER_KINDS = {
    "encoder": (EncoderConfig, Encoder),
    "load_cell": (LoadCellConfig, LoadCell),
    "pmac_feed": (PmacFeedConfig, PmacFeed),
    "dynamometer": (DynamometerConfig, Dynamometer),
    "dac": (DacConfig, Dac),
    "line_profile": (LineProfileConfig, LineProfile),
    "pmac_start": (PmacStartConfig, PmacStart),
}
#: Kinds the gateway sends (the rest are inputs it receives).
OUTPUT_KINDS = ("dac", "pmac_start")


@dataclass(frozen=True)
class DriverSpec:
    name: str
    kind: str
    config: object


@dataclass
class DriverSet:
    """The live drivers of one rig: inputs fed by the dispatcher, DAC banks producing command frames."""

    schema: Schema
    inputs: dict
    dacs: dict
    banks: tuple
    nodes: NodeMonitor
    dispatcher: FrameDispatcher
    input_nodes: dict = None        # input name -> the node numbers that send its message
    program_start: PmacStart | None = None    # the PMAC's program-start output, if the rig has one

    def command_frames(self, volts: Mapping[str, float]) -> list[tuple[int, bytes]]:
        """One frame per DAC message; a channel missing from ``volts`` gets its safe value."""
        out = []
        for bank in self.banks:
            v = [volts.get(d.name, d.safe_code * d.volts_per_code) for d in bank.dacs]
            out.append((bank.frame_id, bank.encode(v)))
        return out

    def safe_frames(self) -> list[tuple[int, bytes]]:
        return [(b.frame_id, b.encode_safe()) for b in self.banks]

    def sync_frame(self, k: int) -> tuple[int, bytes]:
        """SYNC(k) (counter k mod 256): the 256 frames are built once."""
        frames = self.__dict__.get("_sync_frames")
        if frames is None:
            codec = self.schema.message("SYNC")
            frames = self._sync_frames = tuple((SYNC_ID, codec.encode_raw((i,))) for i in range(256))
        return frames[k & 0xFF]

    def sent_ids(self) -> list[int]:
        """The ids this end sends: SYNC, the DAC banks' commands, the program start."""
        ids = [SYNC_ID, *(b.frame_id for b in self.banks)]
        if self.program_start is not None:
            ids.append(self.program_start.frame_id)
        return ids

    def stale(self, k: int) -> list[str]:
        return [n for n, d in self.inputs.items() if d.is_stale(k)]

    def status(self, k: int) -> dict:
        return {"inputs": {n: d.status(k) for n, d in self.inputs.items()},
                "outputs": {n: d.status() for n, d in self.dacs.items()},
                "nodes": self.nodes.status(k),
                "rejected": self.dispatcher.rejections(),
                "ignored": dict(self.dispatcher.ignored)}


@dataclass(frozen=True)
class DriverSpecs:
    """Checked driver settings of one rig."""

    specs: tuple[DriverSpec, ...]
    heartbeat_every: int = DEFAULT_HEARTBEAT_EVERY
    nodes: tuple[str, ...] = ()          # the rig's device nodes (``[rig] nodes``), DBC names

    def build(self, schema: Schema) -> DriverSet:
        inputs, dacs, starts = {}, {}, []
        for s in self.specs:
            _, cls = DRIVER_KINDS[s.kind]
            codec = schema.message(s.config.message)
            obj = cls(s.name, s.config, codec)
            if s.kind == "pmac_start":
                starts.append(obj)
            else:
                (dacs if s.kind == "dac" else inputs)[s.name] = obj
        by_msg: dict[str, list[Dac]] = {}
        for d in dacs.values():
            by_msg.setdefault(d.message, []).append(d)
        banks = tuple(DacBank(schema.message(m), ds) for m, ds in by_msg.items())
        nodes = NodeMonitor(schema, self.nodes, self.heartbeat_every)
        dispatcher = FrameDispatcher(schema, [*inputs.values(), *nodes.inputs])
        dispatcher.refuse_undeclared_heartbeats = True      # the rig declares its nodes (rig.nodes)
        node_of = {n: NODE_NUMBERS[n] for n in self.nodes}
        input_nodes = {name: tuple(node_of[s] for s in schema.message(d.message).senders if s in node_of)
                       for name, d in inputs.items()}
        return DriverSet(schema, inputs, dacs, banks, nodes, dispatcher, input_nodes, starts[0] if starts else None)

    def sample_messages(self, schema: Schema) -> list[str]:
        """Frames of every sample: SYNC, the command messages, the measurement messages (the
        periodic ones are :meth:`periodic_messages`)."""
        cmds = sorted({s.config.message for s in self.specs if s.kind == "dac" and s.config.every_samples == 1})
        meas = sorted({s.config.message for s in self.specs
                       if s.kind not in OUTPUT_KINDS and getattr(s.config, "every_samples", 1) == 1})
        return ["SYNC", *cmds, *meas]

    def periodic_messages(self) -> list[tuple[str, int]]:
        """(message, every_samples) of the measurements and commands sent every few samples, in the
        samples no heartbeat is due."""
        return sorted({(s.config.message, s.config.every_samples) for s in self.specs
                       if getattr(s.config, "every_samples", 1) > 1})

    def measurement_nodes(self, schema: Schema) -> list[str]:
        """Device nodes that send this rig's measurements (DBC senders), each sending a heartbeat."""
        if self.nodes:
            return list(self.nodes)
        nodes = []
        for s in self.specs:
            if s.kind not in OUTPUT_KINDS:
                for n in schema.message(s.config.message).senders:
                    if n not in nodes:
                        nodes.append(n)
        return nodes

    def bus_load(self, schema: Schema, bitrate: int, sample_period_s: float) -> dict:
        return sample_load(schema, self.sample_messages(schema), len(self.measurement_nodes(schema)),
                           self.heartbeat_every, bitrate, sample_period_s, self.periodic_messages())


def parse_drivers(sec: Section, schema: Schema, sample_period_s: float,
                  heartbeat_every: int = DEFAULT_HEARTBEAT_EVERY, nodes: tuple[str, ...] | None = None) -> DriverSpecs:
    """Check every ``[drivers.NAME]`` table of ``sec`` and return the settings."""
    specs = []
    names = [n for n in sec._data]  # noqa: SLF001 - the table's own keys are the driver names
    if not names:
        raise ConfigError(sec.path, "a rig needs at least one driver")
    for name in names:
        d = sec.get_section(name)
        kind = d.get_str("kind", choices=tuple(DRIVER_KINDS))
        cfg_cls, _ = DRIVER_KINDS[kind]
        cfg = d.load(cfg_cls, sample_period_s, skip=("kind",))
        _check_binding(d, schema, cfg)
        specs.append(DriverSpec(name, kind, cfg))
    sec.finish()
    if sum(s.kind == "pmac_start" for s in specs) > 1:
        raise ConfigError(sec.path, "a rig has at most one pmac_start driver (one program to start), got "
                                    f"{[s.name for s in specs if s.kind == 'pmac_start']}")
    # two DAC channels on one signal, or a DAC message with an unbound signal, is a config error
    by_msg: dict[str, list[DriverSpec]] = {}
    for s in specs:
        if s.kind == "dac":
            by_msg.setdefault(s.config.message, []).append(s)
    for m, chans in by_msg.items():
        want, sigs = schema.message(m).signal_names, [c.config.signal for c in chans]
        if sorted(sigs) != sorted(want):
            raise ConfigError(f"{sec.path}", f"DAC message {m} needs exactly one channel per signal {list(want)}, got {sigs}")
        # the channels of one frame go together; a periodic frame goes where no heartbeat is
        # (counter % heartbeat period == 0)
        every = {c.config.every_samples for c in chans}
        key = sec.key(chans[-1].name) + ".every_samples"
        if len(every) > 1:
            raise ConfigError(key, f"the channels of {m} share one frame: give them the same every_samples")
        every = every.pop()
        if every > 1 and every % heartbeat_every:
            raise ConfigError(key, f"{every} is not a multiple of rig.heartbeat_every_samples = {heartbeat_every} "
                                   f"(allowed: 1, or {heartbeat_every}, {2 * heartbeat_every}, ...: a periodic frame "
                                   f"goes in the samples no heartbeat is due)")
    spec = DriverSpecs(tuple(specs), heartbeat_every)
    if nodes is None:        # not declared: the senders of the rig's measurements
        return DriverSpecs(tuple(specs), heartbeat_every, tuple(spec.measurement_nodes(schema)))
    for s in specs:          # every frame the rig reads or writes must be sent or received by a declared node
        codec = schema.message(s.config.message)
        sent = s.kind in OUTPUT_KINDS
        ends = codec.receivers if sent else codec.senders
        if ends and not set(ends) & set(nodes):
            raise ConfigError(sec.key(s.name), f"{s.config.message} is {'received' if sent else 'sent'} by "
                                               f"{', '.join(ends)}, which is not in rig.nodes {list(nodes)}")
    return DriverSpecs(tuple(specs), heartbeat_every, tuple(nodes))


def _check_binding(d: Section, schema: Schema, cfg) -> None:
    try:
        codec = schema.message(cfg.message)
    except SchemaError as exc:
        raise ConfigError(d.key("message"), str(exc)) from None
    sig = getattr(cfg, "signal", None)
    if sig is not None:
        try:
            codec.index(sig)
        except SchemaError as exc:
            raise ConfigError(d.key("signal"), str(exc)) from None
    if isinstance(cfg, PmacFeedConfig) or isinstance(cfg, DynamometerConfig):
        needs = ("feed_raw", "ram_ref_raw", "extrude", "program_state") if isinstance(cfg, PmacFeedConfig) else ("f_x", "f_y", "f_z")
        for n in needs:
            if n not in codec.signal_names:
                raise ConfigError(d.key("message"), f"{cfg.message} lacks signal {n!r} that a {type(cfg).__name__[:-6]} reads")
