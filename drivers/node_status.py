"""Node heartbeats: each node's state, error code and the SYNC it answered; who is due, who is silent.

Every device node has its own heartbeat frame, ``NODE_STATUS_<NODE>`` at id ``0x700 + node`` (as
CANopen's heartbeat), so two nodes never transmit the same id on a real bus. The payload carries
the node number again (checked against the id), its NMT-like state, an error code, and the low 8
bits of the SYNC counter it answered. A node sends it when ``(k mod 256) % heartbeat_every == node``
(the counter, which is all a node that joins a running bus knows of ``k``).

The rig declares its nodes up front (``[rig] nodes``). :class:`NodeMonitor` listens only to the
declared nodes' heartbeats (another node's is a known frame nobody here listens to, counted as
ignored). A heartbeat is matched to the SYNC it answered by its counter: ``answered_k = k - lag``
where ``lag = (k - counter) mod 256`` and ``k`` is the sample being served when it was taken. A
heartbeat with a lag came while a later SYNC was served: the node's answers are late by that many
samples and were taken for the later sample (*out of step*).

Lockstep waits, bounded, for every heartbeat due in the sample (:meth:`NodeMonitor.due`) from a
node that is *expected* (it answered the join, or has been heard): the first heartbeat included,
so none straggles into the next sample.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from .errors import REJECT_REASONS, FrameError
from .schema import Schema

NODE_STATES = ("BOOT", "PRE_OPERATIONAL", "OPERATIONAL", "STOPPED", "FAULT")
#: A node's heartbeat error code. SECOND_SENDER: SYNC or command frames came from a sender other than
#: the one the node joined (seen where the carrier tells senders apart: the CAN stand-in);
#: SYNC_REFUSED: a SYNC whose counter jumped further than the rig allows was refused, not advanced through.
ERROR_CODES = ("NONE", "SYNC_GAP", "BAD_COMMAND", "SENSOR_FAULT", "OVERLOAD", "OVERRUN", "CONFIG", "INTERNAL",
               "SECOND_SENDER", "SYNC_REFUSED")

#: Node numbers of the device nodes (the DBC's node comments); heartbeat id = 0x700 + number.
NODE_NUMBERS = {"CNC_ENC": 1, "CNC_DYN": 2, "FEF_RAM": 3, "FEF_LC": 4, "PMAC_IO": 5, "LINE_SENSOR": 6}
HEARTBEAT_BASE_ID = 0x700

#: Default heartbeat period, samples. Nodes send when (sync counter % period) == node number, so at
#: most one heartbeat shares a sample with the measurements (see drivers.busload).
DEFAULT_HEARTBEAT_EVERY = 10
#: how many of a node's last heartbeats its lag spread is taken over (:attr:`NodeState.lag_spread`)
LAG_MEMORY = 20


def heartbeat_message(node: str) -> str:
    """The DBC message name of ``node``'s heartbeat (``NODE_STATUS_CNC_ENC``, id 0x701)."""
    return f"NODE_STATUS_{node}"


@dataclass
class NodeState:
    node: int
    name: str = ""
    state: int = 0
    error_code: int = 0
    counter: int = 0
    last_k: int | None = None    # the SYNC its last heartbeat answered (matched by the counter)
    expected_from: int | None = None   # expected since this sample (it answered the join)
    heartbeats: int = 0
    lag: int = 0                 # samples between the SYNC the node answered and the one being served
    lag_spread: int = 0          # largest minus smallest lag of its last LAG_MEMORY heartbeats
    recent_lags: list = field(default_factory=list)
    out_of_step: int = 0         # heartbeats that came with a lag

    @property
    def state_name(self) -> str:
        return NODE_STATES[self.state] if self.state < len(NODE_STATES) else "?"

    @property
    def error_name(self) -> str:
        return ERROR_CODES[self.error_code] if self.error_code < len(ERROR_CODES) else "?"


class _HeartbeatInput:
    """The dispatcher's binding for one node's heartbeat message."""

    kind = "node_status"

    def __init__(self, monitor: "NodeMonitor", st: NodeState, message: str):
        self.name = f"node:{st.name}"
        self.message = message
        self._monitor = monitor
        self._st = st

    def on_frame(self, values: tuple, k: int) -> None:
        self._monitor.on_heartbeat(self._st, values, k)

    def reject(self, reason: str) -> None:
        self._monitor.reject(reason)


class NodeMonitor:
    """Tracks the declared nodes' heartbeats. A node is *silent* after ``silent_after_samples``
    without one (counted from the join for a node expected but not heard yet)."""

    kind = "node_status"

    def __init__(self, schema: Schema, declared: tuple[str, ...], heartbeat_every: int = DEFAULT_HEARTBEAT_EVERY,
                 silent_after_samples: int | None = None, name: str = "nodes"):
        self.name = name
        self.heartbeat_every = heartbeat_every
        self.silent_after_samples = silent_after_samples or 3 * heartbeat_every
        self.nodes: dict[int, NodeState] = {}
        self.inputs: list[_HeartbeatInput] = []
        for n in declared:
            st = self.nodes[NODE_NUMBERS[n]] = NodeState(NODE_NUMBERS[n], n)
            self.inputs.append(_HeartbeatInput(self, st, heartbeat_message(n)))
        codec = schema.message(heartbeat_message(declared[0])) if declared else None
        self._i = tuple(codec.index(s) for s in ("node", "state", "error_code", "counter")) if codec else (0, 1, 2, 3)
        # per heartbeat slot (k % every): the nodes that send in it
        self._by_slot = tuple(tuple(s for s in self.nodes.values() if s.node % heartbeat_every == j)
                              for j in range(heartbeat_every))
        self.rejected: Counter[str] = Counter({r: 0 for r in REJECT_REASONS})
        self.frames = 0
        self.out_of_step = 0

    def expect(self, node: int, k: int) -> None:
        """``node`` is live from sample ``k`` on (it answered the join): its heartbeats are due."""
        st = self.nodes.get(node)
        if st is not None and st.expected_from is None:
            st.expected_from = k

    def on_heartbeat(self, st: NodeState, values: tuple, k: int) -> None:
        node, state, err, counter = (values[i] for i in self._i)
        if node != st.node:     # the payload's node number must be the id's
            raise FrameError("out_of_range", f"{heartbeat_message(st.name)} carries node {node}; its id says node {st.node}")
        lag = (k - counter) & 0xFF
        if lag >= 128:          # a counter ahead of the gateway's: no SYNC it could have answered
            raise FrameError("out_of_range", f"{heartbeat_message(st.name)} answers SYNC counter {counter}, "
                                             f"ahead of the gateway's sample {k} ({k & 0xFF} mod 256)")
        # the heartbeat answered SYNC(k - lag); with a lag it came while a later SYNC was served,
        # so the node's answers were taken for that later sample
        st.state, st.error_code, st.counter = state, err, counter
        st.heartbeats += 1
        st.last_k = k - lag
        st.lag = lag
        lags = st.recent_lags
        lags.append(lag)
        if len(lags) > LAG_MEMORY:
            del lags[0]
        st.lag_spread = max(lags) - min(lags)   # (per heartbeat, not per sample)
        if st.expected_from is None:
            st.expected_from = st.last_k
        if lag:
            st.out_of_step += 1
            self.out_of_step += 1
        self.frames += 1

    def reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    def recent_lag(self, st: NodeState, k: int) -> int:
        """How much the age of ``st``'s frames has varied lately: the spread (largest minus smallest)
        of the lags of its last :data:`LAG_MEMORY` heartbeats. A steady lag shifts every frame alike
        and costs a difference over time nothing; a lag that changes (a node catching up) makes one
        step cover more periods than its samples, by at most this much."""
        return st.lag_spread

    def is_silent(self, node: int, k: int) -> bool:
        st = self.nodes.get(node)
        if st is None:
            return True
        since = st.last_k if st.last_k is not None else st.expected_from
        return since is None or k - since >= self.silent_after_samples

    def due(self, k: int) -> list[NodeState]:
        """The expected, not silent nodes whose heartbeat answers SYNC(k)."""
        return [s for s in self._by_slot[(k & 0xFF) % self.heartbeat_every] if not self.is_silent(s.node, k)]

    def status(self, k: int) -> dict:
        return {str(n): {"name": s.name, "state": s.state_name, "error": s.error_name, "counter": s.counter,
                         "age_samples": None if s.last_k is None else k - s.last_k,
                         "silent": self.is_silent(n, k), "lag_samples": s.lag, "out_of_step": s.out_of_step}
                for n, s in sorted(self.nodes.items())}
