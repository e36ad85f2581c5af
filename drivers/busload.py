"""Bus load of one sample on classic CAN.

A standard-id classic CAN frame with ``n`` data bytes is ``47 + 8n`` bits without stuffing; the
``34 + 8n`` bits from SOF to the CRC can be stuffed, at worst one stuff bit per four
(``floor((34 + 8n - 1) / 4)``; Davis et al., Real-Time Systems 35, 2007), i.e. ``55 + 10n`` at
worst: 135 bits for 8 bytes, the "~130 bits" a classic 8-byte frame is usually quoted at.
"""
from __future__ import annotations

from collections.abc import Iterable

from .schema import Schema


def frame_bits(dlc: int, worst_case: bool = True) -> int:
    """Bits on the wire for one standard-id frame of ``dlc`` data bytes (incl. 3-bit interframe space)."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"dlc {dlc} outside 0..8")
    nominal = 47 + 8 * dlc
    return nominal + ((34 + 8 * dlc - 1) // 4 if worst_case else 0)


def sample_load(schema: Schema, messages: Iterable[str], heartbeat_nodes: int, heartbeat_every: int,
                bitrate: int = 1_000_000, sample_period_s: float = 1e-3, periodic: Iterable[tuple[str, int]] = ()) -> dict:
    """Bits of one sample's frames and their share of the bus.

    ``messages`` are the frames sent every sample (SYNC, commands, measurements); NODE_STATUS is
    added for heartbeat samples: with ``heartbeat_every >= heartbeat_nodes`` the staggered
    heartbeats never share a sample, so the worst sample carries one. ``periodic`` frames go in
    the samples no heartbeat is due (counter % heartbeat period == 0): the worst sample carries
    either the heartbeat or those.
    """
    msgs = list(messages)
    per = list(periodic)                         # (message, every_samples)
    per_bits = sum(frame_bits(schema.message(m).length) for m, _ in per)
    per_nominal = sum(frame_bits(schema.message(m).length, False) for m, _ in per)
    per_mean = sum(frame_bits(schema.message(m).length) / every for m, every in per)
    dlcs = [schema.message(m).length for m in msgs]
    hb = schema.message("NODE_STATUS_CNC_ENC").length   # every node's heartbeat has the same length
    per_hb_sample = 1 if heartbeat_every >= heartbeat_nodes else -(-heartbeat_nodes // heartbeat_every)
    if heartbeat_nodes == 0:
        per_hb_sample = 0
    budget = bitrate * sample_period_s
    worst = sum(frame_bits(d) for d in dlcs) + max(per_hb_sample * frame_bits(hb), per_bits)
    nominal = sum(frame_bits(d, False) for d in dlcs) + max(per_hb_sample * frame_bits(hb, False), per_nominal)
    mean = per_mean + (sum(frame_bits(d) for d in dlcs) + heartbeat_nodes / heartbeat_every * frame_bits(hb) if heartbeat_nodes
                       else sum(frame_bits(d) for d in dlcs))
    return {
        "frames": msgs + (["NODE_STATUS_<node>"] * per_hb_sample),
        "periodic_frames": [m for m, _ in per],
        "bits_worst_sample": worst,
        "bits_nominal_sample": nominal,
        "bits_mean_worst_stuffing": round(mean, 1),
        "budget_bits": budget,
        "load_worst": worst / budget,
        "load_mean": mean / budget,
        "within_half": worst <= budget / 2,
    }
