"""Starting the three processes of a HIL run: the virtual rig, the gateway, the controller.

Orchestrating commands (``hil identify``, ``hil bench``, later ``hil run``) on a virtual rig use a
*private session*: their own udp_multicast group and port and their own ipc endpoints, so they
never hear another run, or a gateway a user left running on the same rig. A real rig's bus cannot
be moved, so on a real rig only the endpoints are private.

The gateway never imports ``virtual_hw`` or ``controllers``: it starts them as processes
(``python -m virtual_hw``, ``python -m controllers``).
"""
from __future__ import annotations

import json
import os
import random
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

from drivers.transport.buslog import check_path
from gateway.config import RigConfig, load_rig
from hillink.protocol import GatewayError, request, runtime_dir

VIRTUAL_INTERFACES = ("udp_multicast", "virtual")


def is_virtual(rig: RigConfig) -> bool:
    """A rig whose devices run on this host: a stand-in CAN bus or the shared-memory carrier."""
    t = rig.transport
    return (t.carrier == "shm" or (t.carrier == "can" and t.interface in VIRTUAL_INTERFACES)) and "devices" in rig.data


def private_overrides(rig: RigConfig, tag: str = "") -> list[str]:
    """``--set`` values that give a run its own bus (virtual rigs) and endpoints."""
    r = random.Random(f"{os.getpid()}-{time.time_ns()}-{tag}")
    base = f"ipc://{runtime_dir()}/hil-{rig.name}-{os.getpid()}-{r.randrange(1 << 30):x}"
    out = [f'gateway.control="{base}-control"', f'gateway.observe="{base}-observe"', f'gateway.status="{base}-status"']
    if rig.transport.carrier == "can" and rig.transport.interface == "udp_multicast":
        out += [f'transport.channel="239.77.{r.randint(1, 254)}.{r.randint(1, 254)}"', f"transport.port={r.randint(20000, 60000)}"]
    elif rig.transport.carrier == "can" and rig.transport.interface == "virtual":
        out += [f'transport.channel="hil-{r.randrange(1 << 30):x}"']
    elif rig.transport.carrier == "shm":
        out += [f'transport.name="hil-{rig.name}-{os.getpid()}-{r.randrange(1 << 30):x}"']
    return out


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen
    ready_line: str = ""
    lines: list = field(default_factory=list)
    errors: list = field(default_factory=list)
    _reader: threading.Thread | None = None

    def last_json(self) -> dict | None:
        for line in reversed(self.lines):
            line = line.strip()
            if line.startswith("{"):
                try:
                    return json.loads(line)
                except ValueError:
                    continue
        return None

    def stop(self, timeout_s: float = 10.0) -> int:
        if self.popen.poll() is None:
            self.popen.terminate()
            try:
                self.popen.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(5)
        if self._reader is not None:
            self._reader.join(2)
        return self.popen.returncode


def _spawn(name: str, cmd: list[str], ready_prefix: str | None, timeout_s: float = 30.0) -> Proc:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    proc = Proc(name, p)
    if ready_prefix is not None:
        line = p.stdout.readline()
        if not line.startswith(ready_prefix):
            try:                    # (its stdout closed: it is exiting; its stderr says why)
                p.wait(5)
            except subprocess.TimeoutExpired:
                pass
            err = p.stderr.read() if p.poll() is not None else ""
            p.kill()
            raise RuntimeError(f"{name} did not start ({' '.join(cmd)}): {line.strip()!r} {err.strip()}")
        proc.ready_line = line.strip()

    def _read():
        for line in p.stdout:
            proc.lines.append(line)

    def _read_err():   # an unread stderr pipe fills and blocks the child: always drain it
        for line in p.stderr:
            proc.errors.append(line)
            del proc.errors[:-200]
    proc._reader = threading.Thread(target=_read, daemon=True)
    proc._reader.start()
    threading.Thread(target=_read_err, daemon=True).start()
    return proc


def start_virtual(rig: RigConfig, rig_arg: str, overrides: list[str], idle_exit_s: float = 10.0) -> Proc:
    """The rig's virtual devices; they exit ``idle_exit_s`` after the last SYNC."""
    cmd = [sys.executable, "-m", "virtual_hw", rig.machine, "--rig", rig_arg, "--idle-exit", f"{idle_exit_s:g}"]
    for o in overrides:
        cmd += ["--set", o]
    return _spawn(f"virtual {rig.machine}", cmd, "READY")


def start_controller(name: str, rig_arg: str, overrides: list[str], settings: list[str],
                     idle_exit_s: float = 3.0, extra: list[str] | None = None) -> Proc:
    """``extra``: more ``hil control`` arguments (``--no-lane``)."""
    cmd = [sys.executable, "-m", "controllers", name, "--rig", rig_arg, "--json", "--idle-exit", str(idle_exit_s)]
    cmd += extra or []
    for o in overrides:
        if o.startswith(("gateway.", "rig.name")):
            cmd += ["--set", o]
    for s in settings:
        cmd += ["--set", s]
    return _spawn(f"controller {name}", cmd, None)


#: how long a launched realtime gateway waits for its controller's hello before its first sample, s
REALTIME_WAIT_CONTROLLER_S = 30.0


def start_gateway(rig_arg: str, overrides: list[str], mode: str, record: str | None, duration_s: float | None,
                  extra: list[str] | None = None, wait_controller_s: float | None = None) -> Proc:
    """``wait_controller_s``: the gateway's ``--wait-controller`` (lockstep waits anyway)."""
    cmd = [sys.executable, "-m", "hiltools", "gateway", "--rig", rig_arg, "--mode", mode, "--json"]
    if record:
        cmd += ["--record", record]
    if duration_s is not None:
        cmd += ["--duration", str(duration_s)]
    if wait_controller_s is not None:
        cmd += ["--wait-controller", str(wait_controller_s)]
    for o in overrides:
        cmd += ["--set", o]
    cmd += extra or []
    return _spawn("gateway", cmd, "READY")


def bus_log_args(path: str | None) -> list[str]:
    """The gateway's ``--bus-log`` for a run command (its name checked before anything starts)."""
    if not path:
        return []
    return ["--bus-log", str(check_path(path).resolve())]


def load_private(rig_arg: str, overrides: list[str], tag: str = "") -> tuple[RigConfig, list[str]]:
    rig = load_rig(rig_arg, overrides)
    over = list(overrides) + private_overrides(rig, tag)
    return load_rig(rig_arg, over), over


def recorded_run(what: str, record: str | None, session, metrics) -> tuple[dict, Proc]:
    """One run whose figures come from its record: ``session(record)`` runs the processes
    (:func:`run_session`'s (gateway, controller)), ``metrics(record)`` reads the figures. The record
    goes to a temporary folder unless ``record`` names one; it is kept, and its path said, when the
    run fails; a gateway that failed (exit other than 0, or 1: a fault latched) or a controller that
    did not exit 0 is an error. Returns the figures with ``wall_s`` (the processes' run), and the
    controller's process (its last JSON line: its own counts)."""
    import shutil
    import tempfile
    tmp = None
    if record is None:
        tmp = tempfile.mkdtemp(prefix=f"hil-{what}-")
        record = f"{tmp}/{what}.h5"
    t0 = time.perf_counter()
    try:
        gw, ctl = session(record)
        if gw.popen.returncode not in (0, 1):          # 1: a fault latched; the metrics say which
            raise RuntimeError(f"the gateway failed (exit {gw.popen.returncode}): {''.join(gw.errors[-5:])}")
        if ctl.popen.returncode != 0:
            raise RuntimeError(f"the controller failed: {''.join(ctl.errors[-5:])}")
        wall = time.perf_counter() - t0
        m = metrics(record)
    except BaseException:
        if tmp is not None:
            print(f"hil run {what}: the run failed; its record is kept in {record}", file=sys.stderr)
        raise
    if tmp is not None:                                # a temporary record goes when the run is done
        shutil.rmtree(tmp, ignore_errors=True)
    m["wall_s"] = round(wall, 2)
    return m, ctl


#: Set by a command that runs one session and prints for a person (not --json): each
#: :func:`run_session` then shows a progress bar of the gateway's samples on a terminal.
PROGRESS = {"on": False, "desc": ""}


def show_progress(on: bool, desc: str = "") -> None:
    """Progress bars for this command's sessions (only where stderr is a terminal)."""
    PROGRESS["on"], PROGRESS["desc"] = bool(on) and sys.stderr.isatty(), desc


class SessionProgress:
    """A tqdm bar of a running gateway's samples against ``total``, from its status socket
    (asked twice a second: ~0.2 ms of the gateway's loop each)."""

    def __init__(self, rig: RigConfig, total: int, desc: str):
        from tqdm import tqdm
        self.rig, self.total = rig, total
        self.bar = tqdm(total=total, desc=desc or rig.name, unit="sample", unit_scale=True, file=sys.stderr,
                        leave=False, dynamic_ncols=True)
        self.done = threading.Event()
        self.t = threading.Thread(target=self._poll, daemon=True)
        self.t.start()

    def _poll(self) -> None:
        shown = 0
        while not self.done.wait(0.5):
            try:
                st = request(self.rig.gateway.endpoints.status, {"type": "status"}, timeout_s=0.4,
                             curve=self.rig.gateway.endpoints.curve)["status"]
            except (GatewayError, KeyError):
                continue
            k = min(int(st.get("sample") or 0), self.total)
            if k > shown:
                self.bar.update(k - shown)
                shown = k
            c = st.get("controller")
            self.bar.set_postfix_str(f"{st.get('mode')}, controller {c['name'] if c else 'not yet connected'}, "
                                     f"faults {', '.join(st.get('faults') or []) or 'none'}", refresh=False)

    def close(self) -> None:
        self.done.set()
        self.t.join(2)
        self.bar.close()


def placement(pin: bool) -> dict | None:
    """Where the three processes run when pinned: the gateway alone on one CPU, the device node
    and the controller together on another (they never work at the same time in lockstep: the
    controller waits for the sample the device's answer makes; in realtime the node answers
    in the first part of a period, the controller after it). None: unpinned, or one CPU only."""
    if not pin:
        return None
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None
    if len(cpus) < 2:
        return None
    return {"gateway": [cpus[0]], "device": [cpus[1]], "controller": [cpus[1]]}


def pin_processes(roles: dict[str, "Proc"], where: dict | None) -> dict | None:
    """Pin each role's process (``where``: :func:`placement`); what took effect, or why not."""
    if where is None:
        return None
    try:
        for role, p in roles.items():
            os.sched_setaffinity(p.popen.pid, set(where[role]))
    except OSError as exc:
        return {"error": f"could not pin: {exc}"}
    return where


def prioritise(roles: dict[str, "Proc"], priority: int | None, above: dict | None = None) -> dict | None:
    """SCHED_FIFO at ``priority`` (plus ``above[role]`` for a role named there) for every thread
    of each role's process (needs CAP_SYS_NICE or root); what took effect per role, or why not.
    None: left at normal priority."""
    if priority is None:
        return None
    got = {}
    for role, p in roles.items():
        prio = priority + (above or {}).get(role, 0)
        try:
            tids = [int(t) for t in os.listdir(f"/proc/{p.popen.pid}/task")]
            for t in tids:
                os.sched_setscheduler(t, os.SCHED_FIFO, os.sched_param(prio))
            got[role] = f"SCHED_FIFO {prio} ({len(tids)} threads)"
        except (OSError, AttributeError) as exc:
            got[role] = f"not set: {exc}"
    return got


def run_session(rig: RigConfig, rig_arg: str, overrides: list[str], mode: str, record: str | None,
                duration_s: float, controller: str, settings: list[str], start_devices: bool = True,
                gateway_extra: list[str] | None = None, timeout_s: float = 600.0,
                during=None, keep: dict | None = None, pin: bool | None = None) -> tuple[Proc, Proc]:
    """One run of the three processes: the virtual rig (when ``start_devices``), the gateway for
    ``duration_s``, the controller. Waits for the gateway to finish (and the controller to leave),
    stops whatever is left, and returns (gateway, controller) for their output.

    ``during(procs)``, if given, is called once all three are started (a bench measuring them);
    ``keep``, if given, receives the device process as ``keep["virtual"]`` and where they ran
    as ``keep["placement"]``. ``pin``: the gateway on one CPU, the node and the controller on
    another (:func:`placement`); None: when the rig's processes spin (``transport.wait =
    "spin"``: three spinners left to the scheduler on two cores preempt each other)."""
    procs: list[Proc] = []
    bar = None
    try:
        if start_devices:
            procs.append(start_virtual(rig, rig_arg, overrides))
            if keep is not None:
                keep["virtual"] = procs[-1]
        # realtime: the gateway's loop starts once the controller said hello, after its imports
        # (torch: ~1 s of CPU, which beside the loop starved a node pinned with it for 50 ms)
        gw = start_gateway(rig_arg, overrides, mode, record, duration_s, gateway_extra,
                           REALTIME_WAIT_CONTROLLER_S if mode == "realtime" else None)
        procs.append(gw)
        ctl = start_controller(controller, rig_arg, overrides, settings)
        procs.append(ctl)
        roles = {"gateway": gw, "controller": ctl, **({"device": procs[0]} if start_devices else {})}
        where = pin_processes(roles, placement(rig.transport.spinning if pin is None else pin))
        if keep is not None:
            keep["placement"] = where
        if during is not None:
            during(procs)
        if PROGRESS["on"] and duration_s:
            bar = SessionProgress(rig, int(round(duration_s / rig.sample_period_s)), PROGRESS["desc"])
        gw.popen.wait(timeout=timeout_s)
        try:
            ctl.popen.wait(timeout=30)
        except subprocess.TimeoutExpired:
            pass
        time.sleep(0.05)            # let the output readers catch the last lines
    finally:
        if bar is not None:
            bar.close()
        for p in reversed(procs):
            p.stop()
    return gw, ctl
