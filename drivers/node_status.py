"""NODE_STATUS heartbeats: each node's state, error code and SYNC counter, and whether it is silent."""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

from .errors import REJECT_REASONS
from .schema import MessageCodec

NODE_STATES = ("BOOT", "PRE_OPERATIONAL", "OPERATIONAL", "STOPPED", "FAULT")
ERROR_CODES = ("NONE", "SYNC_GAP", "BAD_COMMAND", "SENSOR_FAULT", "OVERLOAD", "OVERRUN", "CONFIG", "INTERNAL")

#: Node numbers of the device nodes (the DBC's node comments).
NODE_NUMBERS = {"CNC_ENC": 1, "CNC_DYN": 2, "FEF_RAM": 3, "FEF_LC": 4, "PMAC_IO": 5}

#: Default heartbeat period, samples. Nodes send when (sync counter % period) == node number, so at
#: most one heartbeat shares a sample with the measurements (see drivers.busload).
DEFAULT_HEARTBEAT_EVERY = 10


@dataclass
class NodeState:
    node: int
    state: int = 0
    error_code: int = 0
    counter: int = 0
    last_k: int | None = None
    heartbeats: int = 0
    lag: int = 0                 # samples between the SYNC the node answered and the one being served
    out_of_step: int = 0         # heartbeats that came with a lag

    @property
    def state_name(self) -> str:
        return NODE_STATES[self.state] if self.state < len(NODE_STATES) else "?"

    @property
    def error_name(self) -> str:
        return ERROR_CODES[self.error_code] if self.error_code < len(ERROR_CODES) else "?"


class NodeMonitor:
    """Tracks every node heard on NODE_STATUS. A node is *silent* after ``silent_after_samples``."""

    kind = "node_status"

    def __init__(self, codec: MessageCodec, heartbeat_every: int = DEFAULT_HEARTBEAT_EVERY,
                 silent_after_samples: int | None = None, name: str = "nodes"):
        self.name = name
        self.codec = codec
        self.message = codec.name
        self.heartbeat_every = heartbeat_every
        self.silent_after_samples = silent_after_samples or 3 * heartbeat_every
        self._i = tuple(codec.index(s) for s in ("node", "state", "error_code", "counter"))
        self.nodes: dict[int, NodeState] = {}
        self.rejected: Counter[str] = Counter({r: 0 for r in REJECT_REASONS})
        self.frames = 0
        self.out_of_step = 0

    def on_frame(self, values: tuple, k: int) -> None:
        node, state, err, counter = (values[i] for i in self._i)
        st = self.nodes.get(node)
        if st is None:
            st = self.nodes[node] = NodeState(node)
        st.state, st.error_code, st.counter, st.last_k = state, err, counter, k
        st.heartbeats += 1
        # the heartbeat carries the low 8 bits of the SYNC the node answered: a node whose answers
        # arrive while a later SYNC is served is out of step (its frames were taken for that one)
        st.lag = (k - counter) & 0xFF
        if st.lag:
            st.out_of_step += 1
            self.out_of_step += 1
        self.frames += 1

    def reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    def is_silent(self, node: int, k: int) -> bool:
        st = self.nodes.get(node)
        return st is None or st.last_k is None or k - st.last_k >= self.silent_after_samples

    def status(self, k: int) -> dict:
        return {str(n): {"state": s.state_name, "error": s.error_name, "counter": s.counter,
                         "age_samples": None if s.last_k is None else k - s.last_k,
                         "silent": self.is_silent(n, k), "lag_samples": s.lag, "out_of_step": s.out_of_step}
                for n, s in sorted(self.nodes.items())}
