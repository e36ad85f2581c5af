"""Property-based fuzzing (hypothesis) of the codec, the dispatcher with every driver, and the
controller protocol (issue 15). Bounded and derandomized: the same examples every run, so CI time
and results are predictable; ``HIL_FUZZ_EXAMPLES`` raises the count for a longer local hunt."""
import math
import os

import msgpack
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.errors import REJECT_REASONS, FrameError
from drivers.transport.base import Frame
from gateway.config import load_rig
from gateway.link import MAX_MESSAGE_BYTES, ControllerLink
from hillink.protocol import PROTOCOL_VERSION, MESSAGE_TYPES, OutputInfo, ProtocolError, RigInfo, SignalInfo, unpack

N = int(os.environ.get("HIL_FUZZ_EXAMPLES", "200"))
FUZZ = settings(max_examples=N, derandomize=True, database=None, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

# ------------------------------------------------------------------ frames
def _schema():
    from drivers.schema import load_schema
    return load_schema()


SCHEMA = _schema()
_SPECS = {}


def _drivers(rig):
    """A fresh driver set of ``rig`` (the rig file read once)."""
    if rig not in _SPECS:
        _SPECS[rig] = load_rig(rig).drivers
    return _SPECS[rig].build(SCHEMA)


KNOWN_IDS = [m.frame_id for m in SCHEMA.messages]

frames = st.builds(
    Frame,
    arbitration_id=st.one_of(st.sampled_from(KNOWN_IDS), st.integers(0, 0x7FF), st.integers(0x800, 0x1FFFFFFF)),
    data=st.binary(min_size=0, max_size=8),
    timestamp=st.just(0.0),
    is_extended_id=st.booleans(),
    error=st.one_of(st.none(), st.none(), st.none(), st.just("CAN error frame")),
)


@FUZZ
@given(fid=st.sampled_from(KNOWN_IDS), data=st.binary(min_size=0, max_size=9))
def test_codec_decodes_or_refuses_with_a_reason(fid, data):
    codec = SCHEMA.by_id(fid)
    try:
        values = codec.decode(data)
    except FrameError as exc:
        assert exc.reason in REJECT_REASONS and exc.detail
        return
    assert len(values) == len(codec.signal_names)
    assert all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)
    # what decodes re-encodes to the same values (no value is invented or lost; unused bits are padding)
    assert codec.decode(codec.encode_raw(codec.decode_raw(data))) == values


def _snapshot(ds):
    return {n: (d.sample_values(), d.last_k, d.frames) for n, d in ds.inputs.items()}


@pytest.mark.parametrize("rig", ["cnc-virtual", "fef-virtual"])
@FUZZ
@given(batch=st.lists(frames, min_size=1, max_size=40), strict=st.booleans())
def test_dispatcher_and_drivers_survive_any_frame_and_count_every_refusal(rig, batch, strict):
    ds = _drivers(rig)
    d = ds.dispatcher
    d.guard(ds.sent_ids())
    d.answer_once_per_sample(strict)
    for k, f in enumerate(batch):
        k = k // 3                              # a few frames per sample (second answers included)
        before = _snapshot(ds)
        rejected, ignored = d.total_rejected, sum(d.ignored.values())
        took = d.dispatch(f, k)                 # never raises
        after = _snapshot(ds)
        if took:
            assert not f.error and not f.is_extended_id and f.arbitration_id in KNOWN_IDS
            continue
        # refused or ignored: counted somewhere, and no driver's value moved
        assert d.total_rejected > rejected or sum(d.ignored.values()) > ignored
        assert after == before
    for (scope, reason), n in d.rejected.items():
        assert reason in REJECT_REASONS and n > 0
    assert all(set(dr.rejected) <= set(REJECT_REASONS) for dr in ds.inputs.values())


@FUZZ
@given(steps=st.lists(st.tuples(st.integers(-2**31, 2**31 - 1), st.integers(1, 5)), min_size=2, max_size=30))
def test_an_encoder_position_only_moves_by_what_the_axis_can_travel(steps):
    ds = _drivers("cnc-virtual")
    d, x = ds.dispatcher, ds.inputs["x"]
    c = SCHEMA.message("CNC_ENCODER")
    k = 0
    for counts, dk in steps:
        prev, prev_k = x.position_mm, x.last_k
        k += dk
        if d.dispatch(Frame(c.frame_id, c.encode_raw((counts, 0))), k) and prev_k is not None:
            assert abs(x.position_mm - prev) <= 40.0 * 1e-3 * (k - prev_k) + 3 * 1.075e-4


# ------------------------------------------------------------------ the controller protocol
msgpack_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1), st.floats(allow_nan=True),
              st.text(max_size=50), st.binary(max_size=50)),
    lambda children: st.one_of(st.lists(children, max_size=8),
                               st.dictionaries(st.one_of(st.text(max_size=10), st.integers(-5, 5)), children, max_size=8)),
    max_leaves=12)
FIELDS = ("type", "v", "k", "u", "d", "name", "role", "outputs", "trace", "lane")


def _message(draw_fields, typ, ver):
    msg = dict(draw_fields)
    msg["type"] = typ
    msg["v"] = ver
    return msg


messages = st.builds(
    _message,
    st.dictionaries(st.sampled_from(FIELDS), msgpack_values, max_size=6),
    st.one_of(st.sampled_from(MESSAGE_TYPES), msgpack_values),
    st.one_of(st.just(PROTOCOL_VERSION), st.just(PROTOCOL_VERSION), msgpack_values),
)


def _packed(msg) -> bytes:
    try:
        return msgpack.packb(msg, use_bin_type=True)
    except (OverflowError, ValueError, TypeError):
        return b""


@FUZZ
@given(data=st.one_of(st.binary(max_size=200), messages.map(_packed)))
def test_unpack_of_any_bytes_is_a_message_or_a_reasoned_refusal(data):
    """Random bytes (always refused) and packed message-like maps (many of them messages)."""
    try:
        msg = unpack(data)
    except ProtocolError as exc:
        assert exc.reason
        return
    assert isinstance(msg, dict) and msg["v"] == PROTOCOL_VERSION and msg["type"] in MESSAGE_TYPES


def test_unpack_takes_a_well_formed_message():
    """The fuzz above must reach its accepting branch: a well-formed command is a message."""
    msg = {"type": "command", "v": PROTOCOL_VERSION, "k": 3, "u": [1.0, -2.0]}
    assert unpack(msgpack.packb(msg, use_bin_type=True)) == msg


@pytest.fixture(scope="module")
def link():
    ctx = zmq.Context()
    info = RigInfo("fuzz", "cnc", 1e-3, "lockstep", (SignalInfo("x_mm", "mm"),),
                   (OutputInfo("u_x", "V", -10.0, 10.0, 0.0), OutputInfo("u_y", "V", -10.0, 10.0, 0.0)), {})
    events = []
    lk = ControllerLink(ctx, ("u_x", "u_y"), info, "inproc://fuzz-observe", lambda k, kind, detail: events.append(kind),
                        lambda: 0)
    lk.bind("inproc://fuzz-control")
    yield lk
    lk.close()
    ctx.term()


@FUZZ
@given(batch=st.lists(messages, min_size=1, max_size=6), identity=st.sampled_from([b"a", b"b"]))
def test_the_link_answers_any_message_and_takes_only_well_formed_commands(link, batch, identity):
    for k, msg in enumerate(batch):
        link.command = None
        try:
            data = msgpack.packb(msg, use_bin_type=True)
        except (OverflowError, ValueError, TypeError):
            continue
        refused = link.refused_messages
        link._handle(identity, data, k)          # (what service() does per message) never raises
        if link.command is not None:
            assert msg["type"] == "command" and msg.get("k") == k
            assert len(link.command) == 2 and all(type(v) is float for v in link.command)
        elif msg.get("type") == "command":
            assert link.refused_messages > refused     # a command not taken is answered with why


@FUZZ
@given(batch=st.lists(st.tuples(st.one_of(st.lists(st.one_of(st.integers(-10, 10), st.floats(-10, 10)), min_size=2, max_size=2),
                                          st.fixed_dictionaries({"u_x": st.floats(-10, 10), "u_y": st.integers(-10, 10)})),
                                st.booleans()), min_size=1, max_size=8))
def test_after_hello_a_well_formed_command_is_taken_as_floats_and_a_second_one_refused(batch):
    """The accepting branch the fuzz above rarely reaches: after a hello, each sample's first
    well-formed command is taken (numbers as floats, a dict by output name), a second one for the
    same sample is refused and counted."""
    ctx = zmq.Context()
    info = RigInfo("fuzz", "cnc", 1e-3, "lockstep", (SignalInfo("x_mm", "mm"),),
                   (OutputInfo("u_x", "V", -10.0, 10.0, 0.0), OutputInfo("u_y", "V", -10.0, 10.0, 0.0)), {})
    lk = ControllerLink(ctx, ("u_x", "u_y"), info, "inproc://fuzz-observe2", lambda k, kind, detail: None, lambda: 0)
    lk.bind("inproc://fuzz-control2")
    try:
        lk._handle(b"c", msgpack.packb({"type": "hello", "v": PROTOCOL_VERSION, "name": "t"}), None)
        assert lk.slot is not None and lk.slot.identity == b"c"
        for k, (u, again) in enumerate(batch):
            lk.command = None
            lk._handle(b"c", msgpack.packb({"type": "command", "v": PROTOCOL_VERSION, "k": k, "u": u}), k)
            want = [u["u_x"], u["u_y"]] if isinstance(u, dict) else u
            assert lk.command == [float(v) for v in want] and all(type(v) is float for v in lk.command)
            if again:
                refused = lk.slot.refused
                lk._handle(b"c", msgpack.packb({"type": "command", "v": PROTOCOL_VERSION, "k": k, "u": [0, 0]}), k)
                assert lk.slot.refused == refused + 1 and lk.command == [float(v) for v in want]
    finally:
        lk.close()
        ctx.term()


@FUZZ
@given(depth=st.integers(1, 5000), wide=st.integers(0, 3000))
def test_deep_or_wide_messages_within_the_cap_are_refused_cleanly(link, depth, wide):
    """A command whose 'u' is nested ``depth`` deep (built as bytes: msgpack's packer stops at 512)
    and whose trace is ``wide`` numbers: within the size cap it is refused, never a crash."""
    p = msgpack.packb
    data = (b"\x85" + p("v") + p(PROTOCOL_VERSION) + p("type") + p("command") + p("k") + p(0)
            + p("d") + p(list(range(wide))) + p("u") + b"\x91" * depth + b"\x90")
    if len(data) > MAX_MESSAGE_BYTES:
        return
    link.command = None
    refused = link.refused_messages
    link._handle(b"a", data, 0)
    assert link.command is None and link.refused_messages > refused
