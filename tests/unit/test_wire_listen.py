"""``hil wire listen`` follows the bus's own sample clock: the SYNC counter (k mod 256), with the
join's repeated SYNC(0), a skipped slot and the counter's wrap (hiltools.wirecheck.SyncCounter)."""
from drivers.schema import load_schema
from drivers.transport.base import Frame
from hiltools import wirecheck
from hiltools.wirecheck import SyncCounter


def test_sync_counter_follows_the_counter_byte():
    c = SyncCounter()
    assert [c.sync(b) for b in (0, 0, 0)] == [0, 0, 0]              # the join repeats SYNC(0)
    assert [c.sync(b) for b in (1, 2, 4, 5)] == [1, 2, 4, 5]        # slot 3 skipped
    assert c.skipped == 1 and c.syncs == 7
    for b in range(6, 256):
        c.sync(b)
    assert c.sync(0) == 256 and c.sync(1) == 257 and c.skipped == 1  # the wrap is one sample


class _FakeBus:
    def __init__(self, frames):
        self.frames = list(frames)

    def recv(self, timeout):
        return self.frames.pop(0) if self.frames else None

    def close(self):
        pass


def test_listen_counts_samples_and_skipped_slots_from_the_counter(monkeypatch):
    schema = load_schema()
    sync = schema.message("SYNC")
    enc = schema.message("CNC_ENCODER")
    frames = []
    for b in (0, 0, 1, 2, 5, 6):                                     # a join, then slots 3 and 4 skipped
        frames.append(Frame(sync.frame_id, bytes([b])))
        frames.append(Frame(enc.frame_id, enc.encode_raw((1000 * b, -10 * b))))
    monkeypatch.setattr(wirecheck, "open_transport", lambda cfg: _FakeBus(frames))
    out = wirecheck.listen("cnc-virtual", [], 0.2)
    assert out["syncs"] == 6 and out["samples"] == 7 and out["skipped_slots"] == 2, out
    assert out["frames"] == 12
