"""Authenticated remote clients (issue 15): a gateway on TCP serves only CURVE clients whose key
is in its clients directory; the rest are refused in the handshake and counted. ipc endpoints live
in a directory only the user can open."""
import os
import socket
import stat
import tempfile

import pytest

from gateway.curve import check_private_ipc, init_keys
from hillink.curve import CurveClient
from hillink.protocol import GatewayError, endpoints_from_table, request, runtime_dir
from hiltools import launch

pytestmark = pytest.mark.hil


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def keys(tmp_path):
    d = tmp_path / "keys"
    res = init_keys(d, ("client",))
    other = init_keys(tmp_path / "stranger", ("client",))      # a key pair the gateway does not know
    return d, res, other


def test_tcp_endpoints_without_a_curve_key_are_refused_at_load():
    with pytest.raises(ValueError, match="curve_public_key.*hil keys init"):
        endpoints_from_table("r", {"tcp_port": 5600})


def test_right_key_served_wrong_or_no_key_refused_and_counted(keys, shm_name):
    d, res, other = keys
    ports = [_free_port() for _ in range(3)]
    over = [f'gateway.control="tcp://127.0.0.1:{ports[0]}"', f'gateway.observe="tcp://127.0.0.1:{ports[1]}"',
            f'gateway.status="tcp://127.0.0.1:{ports[2]}"', f'gateway.curve_public_key="{res["gateway_public_key"]}"',
            f'gateway.curve_secret_file="{d}/gateway.key_secret"', f'gateway.curve_clients_dir="{d}/clients"',
            f'transport.name="{shm_name}"']
    from gateway.config import load_rig
    dev = launch.start_virtual(load_rig("cnc-virtual", over), "cnc-virtual", over)
    gw = launch.start_gateway("cnc-virtual", over, "realtime", None, 20.0)
    try:
        ep = f"tcp://127.0.0.1:{ports[2]}"
        right = CurveClient(res["gateway_public_key"], str(d / "client.key_secret"))
        st = request(ep, {"type": "status"}, 5.0, curve=right)["status"]
        assert st["security"]["curve"] is True and st["security"]["accepted"] >= 1
        with pytest.raises(GatewayError):            # no CURVE at all: the handshake fails
            request(ep, {"type": "status"}, 1.0)
        stranger = CurveClient(res["gateway_public_key"], other["directory"] + "/client.key_secret")
        with pytest.raises(GatewayError):            # a key not in clients/: ZAP says no
            request(ep, {"type": "status"}, 1.0, curve=stranger)
        wrong_server = CurveClient(other["gateway_public_key"], str(d / "client.key_secret"))
        with pytest.raises(GatewayError):            # the client expects another gateway's key
            request(ep, {"type": "status"}, 1.0, curve=wrong_server)
        sec = request(ep, {"type": "status"}, 5.0, curve=right)["status"]["security"]
        assert sec["refused"]["unknown_key"] >= 1 and sec["refused"]["handshake"] >= 1, sec
        assert sec["accepted"] >= 2
    finally:
        gw.stop()
        dev.stop()


def test_a_gateway_whose_secret_does_not_match_the_rig_key_is_refused(keys, shm_name):
    d, res, other = keys
    port = _free_port()
    over = [f'gateway.control="tcp://127.0.0.1:{port}"', f'gateway.curve_public_key="{other["gateway_public_key"]}"',
            f'gateway.curve_secret_file="{d}/gateway.key_secret"', f'gateway.curve_clients_dir="{d}/clients"',
            f'transport.name="{shm_name}"']
    with pytest.raises(RuntimeError, match="holds the key pair of"):
        launch.start_gateway("cnc-virtual", over, "realtime", None, 5.0)


def test_ipc_endpoints_live_in_a_directory_only_the_user_opens():
    d = runtime_dir()
    assert stat.S_IMODE(os.stat(d).st_mode) == 0o700 and os.stat(d).st_uid == os.getuid()
    check_private_ipc(f"ipc://{d}/hil-x-control")
    assert endpoints_from_table("r", None).control.startswith(f"ipc://{d}/")      # the defaults are inside it
    shared = tempfile.mkdtemp(prefix="hil-shared-", dir=tempfile.gettempdir())
    try:
        os.chmod(shared, 0o755)
        with pytest.raises(RuntimeError, match="can be opened by other users"):
            check_private_ipc(f"ipc://{shared}/x-control")
        os.chmod(shared, 0o700)
        check_private_ipc(f"ipc://{shared}/x-control")
    finally:
        os.rmdir(shared)
