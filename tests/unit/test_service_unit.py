"""A gateway a lab can leave running (issue 32): systemd's notify protocol against a fake
NOTIFY_SOCKET, the unit ``hil service install`` writes (``systemd-analyze verify`` where it is
installed), the run marker behind ``unclean_restart``, and record names one per start."""
import os
import socket
import subprocess
import sys

import pytest

from gateway.runmarker import RunMarker
from gateway.sdnotify import Notifier
from hiltools import systemd
from hiltools.command import CommandError
from hiltools.commands.service import record_name


@pytest.fixture
def notify_socket(tmp_path):
    path = str(tmp_path / "notify")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(2.0)
    yield path, s
    s.close()


def test_ready_watchdog_and_stopping_reach_the_notify_socket(notify_socket):
    path, s = notify_socket
    n = Notifier.from_env({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "4000000", "WATCHDOG_PID": str(os.getpid())})
    assert n.watchdog_s == 4.0 and n.ping_every_s == 2.0
    n.ready("serving; sample 0")
    lines = s.recv(4096).decode().split("\n")
    assert lines[:2] == ["READY=1", "STATUS=serving; sample 0"] and lines[2] == f"MAINPID={os.getpid()}"
    n.ping()
    assert s.recv(4096) == b"WATCHDOG=1"
    n.ping("serving; sample 5000")
    assert s.recv(4096) == b"WATCHDOG=1\nSTATUS=serving; sample 5000"
    n.stopping("stopping")
    assert s.recv(4096) == b"STOPPING=1\nSTATUS=stopping"
    assert n.sent == 4 and n.failed == 0


def test_an_abstract_socket_a_watchdog_for_another_pid_and_none_at_all():
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    name = f"hil-test-notify-{os.getpid()}"
    s.bind("\0" + name)
    s.settimeout(2.0)
    try:
        n = Notifier.from_env({"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"})
        assert n.watchdog_s is None                        # the watchdog is another process's
        n.notify("READY=1")
        assert s.recv(100) == b"READY=1"
    finally:
        s.close()
    assert Notifier.from_env({}) is None                    # started by hand: nothing is sent
    with pytest.raises(ValueError, match="a path"):
        Notifier("relative/path")


def test_a_vanished_socket_is_counted_and_never_raised(tmp_path, caplog):
    n = Notifier(str(tmp_path / "gone"))
    assert n.ping() is False and n.ping() is False
    assert n.failed == 2 and sum("sd_notify" in r.getMessage() for r in caplog.records) == 1


def test_the_installed_unit_verifies_and_a_labs_edits_are_not_overwritten(tmp_path):
    res = systemd.install("cnc-socketcan", str(tmp_path), user="hil", cpu=1)
    unit = tmp_path / "etc/systemd/system/hil-gateway-cnc-socketcan.service"
    text = unit.read_text()
    for line in ("Type=notify", "Restart=on-failure", f"WatchdogSec={systemd.WATCHDOG_S}", "User=hil",
                 "AmbientCapabilities=CAP_NET_RAW CAP_SYS_NICE", "LimitRTPRIO=99", "RestartPreventExitStatus=1",
                 "StandardOutput=journal", "StateDirectory=hil hil/records", "RuntimeDirectory=hil",
                 "RuntimeDirectoryMode=0770", "UMask=0007", "TimeoutStopSec=45"):
        assert line + "\n" in text, line
    assert "CPUAffinity" not in text          # (it would pin every thread, the ZeroMQ I/O ones too, with the loop)
    assert "--state-dir /var/lib/hil" in text and "--record '/var/lib/hil/records/{rig}-{start}.h5'" in text
    assert "--cpu 1" in text and "--rt-priority 80" in text
    assert (tmp_path / "etc/hil/rigs/cnc-socketcan.toml").read_text().startswith("# ")
    env = (tmp_path / "etc/hil/gateway-cnc-socketcan.env").read_text()
    assert "HIL_RIGS=/etc/hil/rigs" in env and "HIL_RUNTIME_DIR=/run/hil" in env
    ok, said = systemd.verify(unit)
    if ok is None:
        pytest.skip(said)
    assert ok, said
    assert systemd.install("cnc-socketcan", str(tmp_path), cpu=1)["written"]   # the same again: fine
    rig = tmp_path / "etc/hil/rigs/cnc-socketcan.toml"
    rig.write_text(rig.read_text() + "\n# the lab's edit\n")
    with pytest.raises(ValueError, match="exist and differ.*--force"):
        systemd.install("cnc-socketcan", str(tmp_path), cpu=1)
    assert "the lab's edit" in rig.read_text()
    systemd.install("cnc-socketcan", str(tmp_path), force=True)
    assert "the lab's edit" not in rig.read_text() and res["then"][-1].startswith("journalctl -u")


def test_systemd_analyze_says_what_is_wrong_in_a_bad_unit(tmp_path):
    bad = tmp_path / "bad.service"
    bad.write_text("[Service]\nType=bogus\nExecStart=/bin/true\n")
    ok, said = systemd.verify(bad)
    if ok is None:
        pytest.skip(said)
    assert ok is False and "bogus" in said


def test_hil_service_install_from_the_command_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "hiltools", "service", "install", "--rig", "fef-socketcan", "--root",
                        str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "hil-gateway-fef-socketcan.service" in r.stdout and "systemctl enable --now" in r.stdout
    r = subprocess.run([sys.executable, "-m", "hiltools", "service", "install", "--rig", "fef-socketcan", "--root",
                        str(tmp_path), "--set", "rig.name=x"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "edit the installed rig file" in r.stderr


def test_the_run_marker_says_an_unclean_end_and_a_clean_end_removes_it(tmp_path):
    m = RunMarker(tmp_path / "state", "cnc-virtual")
    assert m.previous() is None
    m.start()
    said = RunMarker(tmp_path / "state", "cnc-virtual").previous()
    assert f"pid {os.getpid()}" in said and "did not end cleanly" in said
    m.clean_end()
    assert m.previous() is None
    m.path.write_text("garbage")
    assert "did not end cleanly" in m.previous()


def test_record_names_fill_in_the_rig_and_the_start():
    assert record_name(None, "r") is None and record_name("a.h5", "r") == "a.h5"
    name = record_name("/d/{rig}-{start}.h5", "cnc")
    assert name.startswith("/d/cnc-2") and len(name) == len("/d/cnc-20261222T130512.h5")
    with pytest.raises(CommandError, match=r"only \{rig\} and \{start\}"):
        record_name("/d/{date}.h5", "cnc")


def test_a_shared_runtime_dir_is_where_the_service_and_the_labs_users_meet(tmp_path, monkeypatch):
    """HIL_RUNTIME_DIR (the unit's /run/hil): the endpoints and locks there, as they are, for every
    user of the service's group; one that does not exist says so."""
    from hillink.protocol import default_endpoints, runtime_dir
    monkeypatch.setenv("HIL_RUNTIME_DIR", str(tmp_path))
    assert runtime_dir() == str(tmp_path) and default_endpoints("r").control == f"ipc://{tmp_path}/hil-r-control"
    monkeypatch.setenv("HIL_RUNTIME_DIR", str(tmp_path / "missing"))
    with pytest.raises(RuntimeError, match="is not a directory"):
        runtime_dir()


def test_a_vsock_notify_socket_is_said_and_not_used(caplog):
    assert Notifier.from_env({"NOTIFY_SOCKET": "vsock:2:1234"}) is None
    assert "not a Unix socket" in caplog.text
