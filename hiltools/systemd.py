"""``hil service install``: the gateway of one rig as a systemd service on a lab PC.

What it writes (under ``root``, ``/`` on the lab PC; a scratch folder in the tests):

- ``etc/systemd/system/hil-gateway-<rig>.service``: ``Type=notify`` (READY once it serves, a
  watchdog ping twice per ``WatchdogSec`` from the sample loop, :mod:`gateway.sdnotify`),
  ``Restart=on-failure``, stdout/stderr to the journal (``journalctl -u hil-gateway-<rig>``: the
  gateway logs plain lines, the journal stamps them), run as a non-root user with the rights a
  spinning realtime loop on CAN needs (``CAP_NET_RAW`` for the raw CAN socket, ``CAP_SYS_NICE`` and
  ``LimitRTPRIO`` for SCHED_FIFO, ``LimitMEMLOCK``; ``--cpu`` pins the loop's thread alone, as a
  unit's ``CPUAffinity`` would pin every thread, the ZeroMQ I/O ones too, under the loop's FIFO);
  its endpoints in ``/run/hil`` (``RuntimeDirectory``, mode 0770, ``UMask=0007``), where the lab's
  users in its group reach it with ``HIL_RUNTIME_DIR=/run/hil``;
- ``etc/hil/rigs/<rig>.toml``: the rig file, found by name through ``HIL_RIGS=/etc/hil/rigs``
  (edit it there; a built-in rig is copied so that an upgrade does not change a lab's rig);
- ``etc/hil/gateway-<rig>.env``: the environment the unit reads (``HIL_RIGS``, ``HIL_KEYS`` for
  CURVE keys of TCP endpoints), for a lab to add to.

At a restart (a crash, a kill, the watchdog) the outputs start safe as at any start, and because
the unit passes ``--state-dir`` (its ``StateDirectory``, ``/var/lib/hil``), the new gateway latches
``unclean_restart`` until a person says ``hil reset``. Records go to ``/var/lib/hil/records``,
one file per start, named ``<rig>-<start>.h5`` (a day's files sort by name).

It does not create the user, enable the unit or bring the CAN interface up (root's decisions, one
command each; printed at the end), and it refuses to overwrite a lab's edited files unless
``--force``.
"""
from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from gateway.config import load_rig, rig_path

#: the watchdog period the unit asks for, s (the gateway pings twice a period, in its join too)
WATCHDOG_S = 15


def unit_name(rig_name: str) -> str:
    return f"hil-gateway-{rig_name}.service"


def render_unit(rig_name: str, *, user: str = "hil", python: str = sys.executable, cpu: int | None = None,
                rt_priority: int | None = 80, etc: str = "/etc/hil", state: str = "/var/lib/hil") -> str:
    """The unit file's text for ``rig_name`` (every path absolute, as systemd requires)."""
    args = ["-m", "hiltools", "gateway", "--rig", rig_name, "--mode", "realtime",
            "--record", f"{state}/records/{{rig}}-{{start}}.h5", "--state-dir", state]
    if rt_priority is not None:
        args += ["--rt-priority", str(rt_priority)]
    if cpu is not None:
        args += ["--cpu", str(cpu)]
    exec_start = " ".join(shlex.quote(a) for a in [python, *args])
    return f"""\
# The HIL gateway of rig {rig_name}, written by `hil service install` (docs/lab-pc.md).
# systemctl enable --now {unit_name(rig_name)}; journalctl -u {unit_name(rig_name)} -f
[Unit]
Description=HIL gateway for rig {rig_name}
Documentation=file://{etc}/rigs/{rig_name}.toml
After=network.target

[Service]
Type=notify
NotifyAccess=main
ExecStart={exec_start}
EnvironmentFile={etc}/gateway-{rig_name}.env
# a failure (crash, kill, watchdog) restarts it; the new gateway latches unclean_restart until `hil reset`;
# exit 1 (a run that ended with faults latched, stopped by someone other than systemd) is not restarted
Restart=on-failure
RestartPreventExitStatus=1
RestartSec=2
WatchdogSec={WATCHDOG_S}
# (the record's writer may take up to 30 s to close the file)
TimeoutStopSec=45
KillSignal=SIGTERM
User={user}
Group={user}
StateDirectory=hil hil/records
# its endpoints and locks, where the lab's users (group {user}, HIL_RUNTIME_DIR=/run/hil) reach them
RuntimeDirectory=hil
RuntimeDirectoryMode=0770
UMask=0007
# a raw CAN socket, and SCHED_FIFO for the loop (--cpu pins the loop's thread alone, not the service)
AmbientCapabilities=CAP_NET_RAW CAP_SYS_NICE
CapabilityBoundingSet=CAP_NET_RAW CAP_SYS_NICE
LimitRTPRIO=99
LimitMEMLOCK=infinity
StandardOutput=journal
StandardError=journal
SyslogIdentifier=hil-gateway-{rig_name}
NoNewPrivileges=true
ProtectSystem=full
ProtectHome=read-only

[Install]
WantedBy=multi-user.target
"""


def render_env(etc: str = "/etc/hil") -> str:
    return (f"# read by the hil-gateway units (systemd EnvironmentFile: KEY=VALUE lines)\n"
            f"HIL_RIGS={etc}/rigs\nHIL_KEYS={etc}/keys\nHIL_RUNTIME_DIR=/run/hil\nPYTHONUNBUFFERED=1\n")


def install(rig_arg: str, root: str = "/", user: str = "hil", cpu: int | None = None, rt_priority: int | None = 80,
            force: bool = False, python: str = sys.executable) -> dict:
    """Write the unit, the rig file and the environment file under ``root``; what was written, and
    the commands left to root. Refuses (ValueError) to replace a file that differs, unless ``force``."""
    rig = load_rig(rig_arg)                 # checked before anything is written
    src = Path(rig.source) if rig.source else rig_path(rig_arg)
    r = Path(root)
    files = {
        r / "etc/systemd/system" / unit_name(rig.name): render_unit(rig.name, user=user, python=python, cpu=cpu,
                                                                    rt_priority=rt_priority),
        r / "etc/hil/rigs" / f"{rig.name}.toml": src.read_text(),
        r / "etc/hil" / f"gateway-{rig.name}.env": render_env(),
    }
    clash = [str(p) for p, text in files.items() if p.exists() and p.read_text() != text]
    if clash and not force:
        raise ValueError(f"these exist and differ from what would be written (a lab's edits?): {', '.join(clash)}; "
                         "--force replaces them")
    for p, text in files.items():
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    unit = unit_name(rig.name)
    todo = [f"useradd --system --no-create-home --shell /usr/sbin/nologin {user}  # once, if {user} does not exist",
            f"usermod -aG {user} LABUSER; echo 'export HIL_RUNTIME_DIR=/run/hil HIL_RIGS=/etc/hil/rigs' "
            ">> /etc/profile.d/hil.sh  # the lab's users reach the service (hil status/reset/control)",
            "ip link set can0 type can bitrate 1000000 restart-ms 100 && ip link set can0 up  # a CAN rig, at boot",
            "systemctl daemon-reload", f"systemctl enable --now {unit}", f"journalctl -u {unit} -f"]
    return {"rig": rig.name, "unit": unit, "written": [str(p) for p in files], "then": todo}


def verify(unit_file: str | Path) -> tuple[bool | None, str]:
    """``systemd-analyze verify`` on a unit file: (True, '') clean, (False, what it said), or
    (None, why not) where the tool is not there."""
    tool = shutil.which("systemd-analyze")
    if tool is None:
        return None, "systemd-analyze is not installed"
    p = subprocess.run([tool, "verify", str(unit_file)], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "SYSTEMD_LOG_LEVEL": "warning"})
    said = (p.stdout + p.stderr).strip()
    return p.returncode == 0 and not said, said


__all__ = ["render_unit", "render_env", "install", "verify", "unit_name", "WATCHDOG_S"]
