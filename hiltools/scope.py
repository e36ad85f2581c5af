"""``hil scope --rig RIG [--port P]``: a live scope in the browser, like LinuxCNC's halscope.

A web page served on 127.0.0.1 (one port: the page over HTTP, its data over a WebSocket, both by
the ``websockets`` library) that shows, live, from a running gateway:

- the chosen input signals against time (a rolling window), one plot per unit;
- requested against applied outputs (the controller's command and what the safety supervisor let
  through to the DACs), V;
- the latched faults and the safety events as they happen;
- the loop's timing (SYNC lateness and controller turnaround p50/p99, skipped slots, missed
  commands) and the controller's connection;
- the gateway's state: ``live`` (samples arriving), ``waiting`` (the gateway answers but no
  samples come: a lockstep gateway waiting for its controller), ``stopped`` (neither samples nor
  an answer for 1 s; the plot says so and greys out, it does not freeze as if live).

How it works: a feed thread is an observer of the gateway (``hello`` with ``role = "observer"`` on
the control socket for the signal names and units, then a SUB on the observe endpoint) and asks the
status socket twice a second. The SUB is *conflating* (``zmq.CONFLATE``: it holds only the newest
sample), and the feed takes it ``MAX_POINTS_PER_S`` times a second: the decimation for the browser
costs nothing per sample (ZeroMQ's I/O thread drops the rest unread; unpacking every sample of a
5 kHz lockstep gateway took a core's worth of the scope's CPU away from the loop's processes on
2 cores), whatever the gateway's rate. The points go to a ring, and the server pushes what is new
to each browser ``--rate`` times a second (25 by default). A point is the sample that was newest
when taken, so the trace is a sampling of the signal at ~250 points a second (a one-sample spike
may fall between two points: the record has every sample). The gateway's cost is one msgpack'd
observer message per sample, published without blocking (``zmq.NOBLOCK``: a slow scope drops
samples, never the loop); ``hil bench loop --scope`` measures it (docs/tools.md).

It survives the gateway: a gateway that stops, restarts (even with other signals) or never came
is re-joined by the feed, which says hello again every second until one answers.
"""
from __future__ import annotations

import asyncio
import json
import math
import threading
import time
from collections import deque
from importlib import resources

import zmq

from gateway.config import load_rig
from hillink.curve import secure_client
from hillink.protocol import GatewayError, pack, request, unpack

#: points a second kept for the browser, at most (every ``stride``-th sample of a faster gateway)
MAX_POINTS_PER_S = 250
#: the ring of points kept for late-joining pages: 20 s at MAX_POINTS_PER_S
RING_POINTS = 20 * MAX_POINTS_PER_S
#: seconds without a sample after which the gateway is not "live"; without any answer, "stopped"
QUIET_S = 0.5
STOPPED_S = 1.0
STATUS_EVERY_S = 0.5


class Feed(threading.Thread):
    """The gateway's samples and status, kept for the pages (one feed per scope)."""

    def __init__(self, endpoints, ctx: zmq.Context | None = None):
        super().__init__(daemon=True, name="scope-feed")
        self.eps = endpoints
        self.ctx = ctx or zmq.Context.instance()
        self.lock = threading.Lock()
        self.points: deque = deque(maxlen=RING_POINTS)   # (seq, k, t, x, a, r)
        self.seq = 0
        self.rig: dict | None = None                      # RigInfo.to_dict() from the welcome
        self.rig_seq = 0                                  # bumps when a (new) gateway welcomed us
        self.status: dict | None = None
        self.status_seq = 0
        self.last_sample_wall = 0.0
        self.last_answer_wall = 0.0
        self.samples_seen = 0
        self.last_k = -1
        self.stride = 1
        self._stop = threading.Event()

    # -------------------------------------------------------------- gateway side
    def _socket(self, kind):
        s = self.ctx.socket(kind)
        s.setsockopt(zmq.LINGER, 0)
        if self.eps.curve is not None and self.eps.tcp:
            secure_client(s, self.eps.curve)
        return s

    def _hello(self) -> dict | None:
        """The rig as the gateway describes it to an observer, or None when none answers."""
        s = self._socket(zmq.DEALER)
        try:
            s.connect(self.eps.control)
            s.send(pack({"type": "hello", "role": "observer", "name": "hil scope"}))
            if not s.poll(500):
                return None
            msg = unpack(s.recv())
            return msg.get("rig") if msg.get("type") == "welcome" else None
        except Exception:
            return None
        finally:
            s.close(0)

    def run(self) -> None:
        sub = None
        next_status = 0.0
        next_hello = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if sub is None and now >= next_hello:
                rig = self._hello()
                next_hello = now + 1.0
                if rig is not None:
                    sub = self._socket(zmq.SUB)
                    sub.setsockopt(zmq.CONFLATE, 1)        # only the newest sample is kept
                    sub.setsockopt(zmq.SUBSCRIBE, b"")
                    sub.connect(self.eps.observe)
                    with self.lock:
                        self.rig, self.rig_seq = rig, self.rig_seq + 1
                        self.points.clear()
                        self.last_answer_wall = now
            if now >= next_status:
                next_status = now + STATUS_EVERY_S
                self._ask_status()
            if sub is None:
                self._stop.wait(0.05)
                continue
            if sub.poll(50):
                self._take(sub)
                self._stop.wait(1.0 / MAX_POINTS_PER_S)    # the decimation: the next point a period on
            now = time.monotonic()
            if self.last_answer_wall and now - max(self.last_answer_wall, self.last_sample_wall) > STOPPED_S * 0.8:
                rig = self._hello()                        # quiet: is it still there (a lockstep gateway waiting)?
                if rig is None or rig != self.rig:
                    sub.close(0)                           # gone, or another run: say hello again
                    sub, next_hello = None, 0.0
                else:
                    with self.lock:
                        self.last_answer_wall = time.monotonic()
        if sub is not None:
            sub.close(0)

    def _take(self, sub) -> None:
        try:
            m = unpack(sub.recv(zmq.NOBLOCK))
        except zmq.Again:
            return
        except Exception:               # not a message of the protocol: skipped
            return
        if m.get("type") != "sample":
            return
        now = time.monotonic()
        with self.lock:
            k = m.get("k", -1)
            if k < self.last_k:                            # a new run of the gateway (k from 0 again)
                self.points.clear()
            elif self.last_k >= 0 and k > self.last_k:
                self.stride = k - self.last_k              # samples per point, as it goes
            self.last_k = k
            self.samples_seen += 1
            self.seq += 1
            self.points.append((self.seq, k, m.get("t"), _finite(m.get("x")), _finite(m.get("a")), _finite(m.get("r"))))
            self.last_sample_wall = now

    def _ask_status(self) -> None:
        try:
            reply = request(self.eps.status, {"type": "status"}, timeout_s=0.3, curve=self.eps.curve)
        except GatewayError:
            return
        except Exception:
            return
        st = reply.get("status") if reply.get("type") == "status" else None
        if st is None:
            return
        brief = {k: st.get(k) for k in ("rig", "mode", "sample", "samples", "faults", "recent_events", "timing",
                                        "controller", "uptime_s", "program")}
        with self.lock:
            self.status, self.status_seq = brief, self.status_seq + 1
            self.last_answer_wall = time.monotonic()

    def stop(self) -> None:
        self._stop.set()

    # -------------------------------------------------------------- page side
    def state(self) -> str:
        now = time.monotonic()
        if now - self.last_sample_wall < QUIET_S:
            return "live"
        if self.last_answer_wall and now - self.last_answer_wall < STOPPED_S:
            return "waiting"
        return "stopped"

    def since(self, seq: int, rig_seq: int, status_seq: int) -> dict:
        """What a page that has seen up to ``seq`` (and rig ``rig_seq``, status ``status_seq``) lacks."""
        with self.lock:
            msg = {"state": self.state(), "samples_seen": self.samples_seen, "stride": self.stride}
            if rig_seq != self.rig_seq and self.rig is not None:
                msg["rig"] = self.rig
                msg["rig_seq"] = self.rig_seq
                seq = 0                                   # a new gateway: everything it has
            if status_seq != self.status_seq and self.status is not None:
                msg["status"] = self.status
                msg["status_seq"] = self.status_seq
            pts = [p for p in self.points if p[0] > seq] if self.points and self.points[-1][0] > seq else []
            if pts:
                msg["k"] = [p[1] for p in pts]
                msg["t"] = [p[2] for p in pts]
                msg["x"] = [p[3] for p in pts]
                msg["a"] = [p[4] for p in pts]
                msg["r"] = [p[5] for p in pts]
                msg["seq"] = pts[-1][0]
            return msg


def _finite(xs):
    """JSON has no NaN: absent values go to the page as null."""
    if xs is None:
        return None
    return [v if isinstance(v, (int, float)) and math.isfinite(v) else None for v in xs]


def page_html() -> str:
    return resources.files("hiltools").joinpath("scope.html").read_text()


class ScopeServer:
    """The page and its WebSocket on ``host:port`` (0: a free port), fed by a :class:`Feed`."""

    def __init__(self, feed: Feed, host: str = "127.0.0.1", port: int = 8765, rate_hz: float = 25.0,
                 title: str = "hil scope", signals: list[str] | None = None, window_s: float = 5.0):
        if not 1.0 <= rate_hz <= 60.0:
            raise ValueError(f"--rate {rate_hz}: allowed 1-60 updates a second")
        if not 0.5 <= window_s <= 20.0:
            raise ValueError(f"--window {window_s}: allowed 0.5-20 s (the scope keeps 20 s)")
        self.feed, self.host, self.port, self.period = feed, host, port, 1.0 / rate_hz
        self.config = {"title": title, "signals": signals or [], "window_s": window_s, "rate_hz": rate_hz}
        self.clients = 0
        self.pushes = 0

    def _http(self, connection, req):
        from websockets.datastructures import Headers
        from websockets.http11 import Response
        if req.path.split("?")[0] == "/ws":
            return None                                   # the WebSocket
        if req.path.split("?")[0] not in ("/", "/index.html"):
            return Response(404, "Not Found", Headers([("Content-Type", "text/plain")]), b"not found\n")
        body = page_html().replace("/*CONFIG*/null", json.dumps(self.config)).encode()
        return Response(200, "OK", Headers([("Content-Type", "text/html; charset=utf-8"), ("Cache-Control", "no-store")]),
                        body)

    async def _client(self, ws):
        self.clients += 1
        seq = rig_seq = status_seq = -1
        try:
            while True:
                msg = self.feed.since(seq, rig_seq, status_seq)
                seq = msg.get("seq", 0 if "rig" in msg else seq)
                rig_seq = msg.get("rig_seq", rig_seq)
                status_seq = msg.get("status_seq", status_seq)
                await ws.send(json.dumps(msg, separators=(",", ":")))
                self.pushes += 1
                await asyncio.sleep(self.period)
        except Exception:          # the page went away (closed tab, reload): that client only
            pass
        finally:
            self.clients -= 1

    async def serve(self, ready=None, stop: asyncio.Event | None = None) -> None:
        from websockets.asyncio.server import serve
        async with serve(self._client, self.host, self.port, process_request=self._http, compression=None) as server:
            self.port = server.sockets[0].getsockname()[1]
            if ready is not None:
                ready(self)
            await (stop.wait() if stop is not None else asyncio.Future())


def run_scope(rig_arg: str, overrides, port: int, rate_hz: float, signals, window_s: float) -> int:
    import signal

    rig = load_rig(rig_arg, list(overrides))
    feed = Feed(rig.gateway.endpoints)
    server = ScopeServer(feed, port=port, rate_hz=rate_hz, title=f"hil scope: {rig.name}", signals=signals,
                         window_s=window_s)
    feed.start()

    def ready(s):
        print(f"SCOPE http://{s.host}:{s.port}/ (rig {rig.name}; Ctrl-C stops)", flush=True)

    async def main():
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await server.serve(ready, stop)

    try:
        asyncio.run(main())
    except OSError as exc:
        raise RuntimeError(f"hil scope cannot listen on 127.0.0.1:{port}: {exc} (choose another --port, or 0)") from None
    finally:
        feed.stop()
    return 0
