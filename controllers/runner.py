"""Connect any controller to a gateway: ``hil control NAME --rig RIG [--set k=v]``.

The runner says hello, hands the rig description to ``controller.reset(rig)``, then for each
sample calls ``controller.step(sample)`` and sends the command back, until the controller is done,
the gateway stops sending samples for ``idle_exit_s``, or SIGTERM/Ctrl-C.
"""
from __future__ import annotations

import gc
import sys
import time

from hillink.protocol import GatewayClient
from hilconf.procstats import LoopCost, Profile
from hilconf.signals import StopOnSignals

from .base import Controller


#: samples between two looks at the clock for the status line (the loop never looks per sample)
STATUS_CHECK_EVERY = 512


class ControllerFailed(Exception):
    """The controller's ``step`` (or ``resume``) raised, or its command could not be sent: the gateway
    was told (``controller_error``); ``result`` holds the run's counts up to then."""

    def __init__(self, message: str, result: dict):
        super().__init__(message)
        self.result = result


def _failure(exc: BaseException, k: int, rig) -> str:
    """What failed at sample ``k``, in words, with the rig's valid names (a KeyError is often a
    signal or output name mistyped)."""
    text = f"{type(exc).__name__}: {exc}"
    if rig is not None and isinstance(exc, KeyError):
        text += f" (this rig's signals: {', '.join(rig.signal_names)}; outputs: {', '.join(rig.output_names)})"
    return f"failed at sample {k}: {text}"


def describe(res: dict) -> str:
    """The runner's counts in words (the status line and the last line of ``hil control``)."""
    n, refused, late = res["samples"], res["refusals"], res.get("late_refusals", 0)
    s = f"{res['controller']}: {n} samples answered"
    if late:
        s += (f", {late} of its commands refused by the gateway as late (they answered a sample the gateway "
              "had already served; it held the previous command)")
    if refused - late:
        s += f", {refused - late} {'other ' if late else ''}refusal(s) from the gateway (the first: {res.get('first_refusal')})"
    if not refused:
        s += ", every command taken" if n else ", no command sent"
    if res.get("us_per_step") is not None:
        s += f", {res['us_per_step']:.1f} us per step"
    if res.get("resumes"):
        s += f", resumed {res['resumes']} time(s) after a reset"
    return s


def run(controller: Controller, endpoint: str, name: str | None = None, idle_exit_s: float = 5.0,
        connect_timeout_s: float = 30.0, max_samples: int | None = None, lane: bool | None = None,
        curve=None, status=None, status_every_s: float = 5.0) -> dict:
    """``lane``: a shared-memory lane to the gateway (None: when the endpoint is ipc:// on this
    host, :func:`hillink.protocol.lane_possible`; False: the socket only). ``curve``: the CURVE
    keys of a TCP endpoint (``Endpoints.curve``). ``status(text)``, if given, gets a line in words
    every ``status_every_s`` while samples come (``hil control`` on a terminal prints it)."""
    stop = StopOnSignals().install()
    names = controller.trace_names()
    link = GatewayClient(endpoint, name or controller.name, trace=list(names) if names else None, lane=lane, curve=curve)
    n = 0
    on_lane = None
    resumes, was_resumed = 0, False
    failure = None                  # what failed, told to the gateway in the bye
    t_step = 0.0
    cost = LoopCost()               # from the first sample to the last before going idle
    profile = Profile("controller")
    try:
        on_lane = _join(link, controller, connect_timeout_s)
        last = time.monotonic()
        next_status = last + status_every_s
        while not stop.requested and not controller.done:
            s = link.next_sample(0.2)
            if s is None:
                if cost.started and not cost.ended:
                    cost.stop(n)
                if time.monotonic() - last > idle_exit_s:
                    break
                continue
            if not cost.started:
                profile.start()
                cost.start(n)
            elif cost.ended:
                cost.resume()
            last = time.monotonic()
            try:
                dt, resumed = _answer(controller, link, s, names, was_resumed)
            except Exception as exc:        # the controller's fault: the gateway is told, outputs go safe
                failure = _failure(exc, s.k, link.rig)
                raise ControllerFailed(f"{controller.name} {failure}",
                                       _counts(controller, link, n, t_step, resumes)) from exc
            t_step += dt
            resumes += resumed and not was_resumed      # (said again until the release: one resume)
            was_resumed = resumed
            n += 1
            if max_samples is not None and n >= max_samples:
                break
            if status is not None and n % STATUS_CHECK_EVERY == 0 and time.monotonic() >= next_status:
                next_status = time.monotonic() + status_every_s
                status(describe(_counts(controller, link, n, t_step, resumes)) + f" (at sample {s.k})")
    finally:
        gc.unfreeze()
        if not cost.ended:
            cost.stop(n)
        profile.stop()
        link.close(failure)
        stop.restore()
    return {**_counts(controller, link, n, t_step, resumes), "done": controller.done, "lane": on_lane,
            "process": cost.report(), **controller.stats()}


def _answer(controller: Controller, link: GatewayClient, s, names, was_resumed: bool = False) -> tuple[float, bool]:
    """Sample ``s`` to the controller (``resume`` first after a reset: on the first sample that says
    ``resumed``, ``was_resumed`` False; the gateway says it again until the command comes, and a
    resume slower than a period must not be repeated on each), its command to the gateway; (s
    spent in the controller, whether the sample said resumed)."""
    t0 = time.perf_counter()
    if s.resumed and not was_resumed:
        controller.resume(s)
    u = controller.step(s)
    dt = time.perf_counter() - t0
    link.send_command(s.k, u, controller.trace() if names else None)
    return dt, s.resumed


def _join(link: GatewayClient, controller: Controller, connect_timeout_s: float) -> bool:
    """Connect (waiting at most ``connect_timeout_s`` s), reset the controller, freeze the heap; whether on a lane."""
    def waiting(after_s: float) -> None:
        print(f"hil control: no gateway answered on {link.endpoint} in {after_s:g} s; waiting up to "
              f"{connect_timeout_s:g} s (start one: `hil gateway --rig RIG`)", file=sys.stderr, flush=True)

    rig = link.connect(connect_timeout_s, notice=waiting)
    on_lane = link.lane is not None         # (said in the result: the link is closed by then)
    controller.reset(rig)
    # what exists now (imports: torch, numpy; the controller's tables) is never scanned again
    # by the cyclic collector (a full collection would scan all of it: a late command)
    gc.collect()
    gc.freeze()
    return on_lane


def _counts(controller: Controller, link: GatewayClient, n: int, t_step: float, resumes: int) -> dict:
    """The run's counts (``t_step``: s in ``step`` over ``n`` samples): the status line's and the result's, one place."""
    return {"controller": controller.name, "samples": n, "refusals": link.refusals, "late_refusals": link.late_refusals,
            "first_refusal": link.first_error.get("reason") if link.first_error else None,
            "us_per_step": round(1e6 * t_step / n, 2) if n else None, "resumes": resumes}
