import platform

import pytest

from drivers.errors import ConfigError
from gateway.config import list_rigs, load_rig, parse_override


def test_builtin_rigs_load():
    assert {"cnc-virtual", "cnc-socketcan", "fef-virtual", "fef-socketcan"} <= set(list_rigs())
    r = load_rig("cnc-virtual")
    assert r.machine == "cnc" and r.sample_period_s == 1e-3
    assert r.transport.carrier == "shm" and r.transport.name == "hil-cnc-virtual" and r.transport.spin_us is None
    assert load_rig("cnc-socketcan").transport.describe() == {
        "carrier": "can", "interface": "socketcan", "channel": "can0", "bitrate": 1_000_000}


@pytest.mark.parametrize("machine", ["cnc", "fef"])
def test_virtual_and_socketcan_rigs_differ_only_in_transport(machine):
    v, s = load_rig(f"{machine}-virtual").data, load_rig(f"{machine}-socketcan").data
    strip = lambda d: {k: val for k, val in d.items() if k not in ("transport",)}  # noqa: E731
    sv, ss = strip(v), strip(s)
    sv["rig"] = {k: x for k, x in sv["rig"].items() if k not in ("name", "description")}
    ss["rig"] = {k: x for k, x in ss["rig"].items() if k not in ("name", "description")}
    assert sv == ss
    assert v["transport"] != s["transport"]


def test_set_overrides_a_value():
    r = load_rig("cnc-virtual", ["drivers.x.resolution_mm=2e-4", 'transport.name="hil-x"'])
    assert r.drivers.specs[0].config.resolution_mm == 2e-4
    assert r.transport.name == "hil-x"


def test_the_can_standin_is_a_few_overrides_away():
    from drivers.transport import can_standin
    r = load_rig("cnc-virtual", can_standin("239.1.2.3", 45000))
    assert (r.transport.carrier, r.transport.interface, r.transport.channel, r.transport.port) == (
        "can", "udp_multicast", "239.1.2.3", 45000)


def test_wait_spin_keeps_every_reader_spinning_and_refuses_a_spin_us_beside_it():
    from drivers.transport import SPIN_ALWAYS_US
    from virtual_hw.config import load_virtual_rig
    over = ['transport.wait="spin"']
    r = load_rig("cnc-virtual", over)
    assert r.transport.spinning and r.transport.spin_us == SPIN_ALWAYS_US
    assert r.transport.describe()["wait"] == "spin"
    assert load_virtual_rig("cnc-virtual", over).header.transport == r.transport   # the node reads the same
    assert load_rig("cnc-socketcan", over).transport.spinning                      # (the clock and the lane)
    assert not load_rig("cnc-virtual").transport.spinning
    with pytest.raises(ConfigError, match="not used with wait") as e:
        load_rig("cnc-virtual", over + ["transport.spin_us=50"])
    assert e.value.key == "transport.spin_us"


@pytest.mark.parametrize("override,key,words", [
    ("drivers.x.resolution_mm=-1", "drivers.x.resolution_mm", "greater than 0"),
    ("drivers.x.resolutoin_mm=1e-4", "drivers.x.resolutoin_mm", "unknown key"),
    ("drivers.u_x.limit_V=12", "drivers.u_x.limit_V", "above the maximum 10.0"),
    ("drivers.x.signal=z_counts", "drivers.x.signal", "x_counts, y_counts"),
    ("drivers.x.kind=encodr", "drivers.x.kind", "allowed: encoder"),
    ("drivers.zz.kind=encoder", "drivers.zz", "no such table"),
    ("transport.spin_us=-1", "transport.spin_us", "below the minimum 0.0"),
    ('transport.name="../etc"', "transport.name", "letters, digits"),
    ("transport.port=80", "transport.port", "unknown key"),
    ('transport.wait="busy"', "transport.wait", "allowed: sleep, spin"),
    ("rig.machine=lathe", "rig.machine", "allowed: cnc, fef"),
    ("drivers.force.gain_N_per_count=0", "drivers.force.gain_N_per_count", "must not be 0"),
])
def test_bad_values_are_refused_naming_the_key_and_range(override, key, words):
    rig = "fef-virtual" if "force" in override else "cnc-virtual"
    with pytest.raises(ConfigError) as e:
        load_rig(rig, [override])
    assert e.value.key.startswith(key), str(e.value)
    assert words in str(e.value)


def test_override_syntax():
    assert parse_override("a.b=3") == (["a", "b"], 3)
    assert parse_override("a.b=can1") == (["a", "b"], "can1")
    assert parse_override("a.b=true") == (["a", "b"], True)
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        parse_override("a.b")


def test_unknown_rig_lists_the_builtin_ones():
    with pytest.raises(ConfigError, match="cnc-virtual"):
        load_rig("cnc-virtul")


def test_dac_message_needs_every_channel(tmp_path):
    text = (load_rig("cnc-virtual").source and open(load_rig("cnc-virtual").source).read())
    text = text.split("[drivers.u_y]")[0]
    p = tmp_path / "rig.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match="one channel per signal"):
        load_rig(p)


def test_a_labs_rig_folder_on_HIL_RIGS_is_found_by_name(tmp_path, monkeypatch):
    from gateway.config import rig_path
    src = rig_path("cnc-virtual").read_text().replace('name = "cnc-virtual"', 'name = "lab-cnc"')
    (tmp_path / "lab-cnc.toml").write_text(src)
    monkeypatch.setenv("HIL_RIGS", f"{tmp_path / 'missing'}:{tmp_path}")
    assert "lab-cnc" in list_rigs() and "cnc-virtual" in list_rigs()
    assert load_rig("lab-cnc").name == "lab-cnc"
    with pytest.raises(ConfigError, match=r"no rig named 'nope'.*lab-cnc.*HIL_RIGS names folders that do not exist: .*missing"):
        rig_path("nope")


def test_a_controller_finds_a_labs_rig_by_name_as_the_gateway_does(tmp_path, monkeypatch):
    """The controller reads only the rig's endpoints (hillink.protocol.rig_endpoints), through the
    same lookup: a lab rig on HIL_RIGS that shares a built-in's name is the lab's to both."""
    from gateway.config import rig_path
    from hillink.protocol import rig_endpoints
    src = rig_path("cnc-virtual").read_text().replace('name = "cnc-virtual"', 'name = "lab-cnc"')
    (tmp_path / "cnc-virtual.toml").write_text(src)
    monkeypatch.setenv("HIL_RIGS", str(tmp_path))
    assert rig_path("cnc-virtual") == tmp_path / "cnc-virtual.toml"
    assert rig_endpoints("cnc-virtual").control == load_rig("cnc-virtual").gateway.endpoints.control
    assert "lab-cnc" in rig_endpoints("cnc-virtual").control
    with pytest.raises(ValueError, match="no rig named 'nope'"):
        rig_endpoints("nope")


@pytest.mark.parametrize("name", ["../../etc/evil", "a" * 300, "", ".hidden", "has space", "-dash"])
def test_a_rig_name_is_a_name_not_a_path(name):
    """The rig's name makes its endpoints, lock and shared-memory segment: no path characters, a
    length limit, checked at load."""
    with pytest.raises(ConfigError, match="rig.name.*letters, digits"):
        load_rig("cnc-virtual", [f'rig.name="{name}"'])


def test_a_bad_rig_name_is_exit_2_with_no_traceback():
    import subprocess
    import sys
    r = subprocess.run([sys.executable, "-m", "hiltools", "gateway", "--rig", "cnc-virtual", "--set",
                        'rig.name="../../etc/evil"'], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "rig.name" in r.stderr and "Traceback" not in r.stderr, r


def test_the_record_writer_is_a_process_on_x86_64_and_a_thread_elsewhere_by_default(monkeypatch):
    """auto (the default) resolves at load, so the settings say what runs: the process where the
    ring may be read without locks (x86-64's store order), else the thread; a process asked for
    on another machine is refused at load, naming the machine."""
    if platform.machine() != "x86_64":
        pytest.skip("the default's x86-64 half: this machine is " + platform.machine())
    assert load_rig("cnc-virtual").gateway.record_writer == "process"
    assert load_rig("cnc-virtual", ['gateway.record_writer="thread"']).gateway.record_writer == "thread"
    assert load_rig("cnc-virtual", ['gateway.record_writer="process"']).gateway.record_writer == "process"
    with pytest.raises(ConfigError, match="gateway.record_writer: 'fork' is not allowed; allowed: auto, thread, process"):
        load_rig("cnc-virtual", ['gateway.record_writer="fork"'])
    monkeypatch.setattr(platform, "machine", lambda: "aarch64")
    assert load_rig("cnc-virtual").gateway.record_writer == "thread"
    assert load_rig("cnc-virtual", ['gateway.record_writer="thread"']).gateway.record_writer == "thread"
    with pytest.raises(ConfigError, match="gateway.record_writer: 'process' is not allowed here: .*store order; "
                                          "this machine is aarch64; allowed: thread, auto"):
        load_rig("cnc-virtual", ['gateway.record_writer="process"'])


def test_a_rig_file_path_resolves_from_the_working_directory_for_gateway_and_controller(tmp_path, monkeypatch):
    """``--rig sub/my-cnc.toml`` from another directory (issue 32 said it worked only from the
    file's own): the gateway's rig and the controller's endpoints both load it from the cwd."""
    from gateway.config import rig_path
    from hillink.protocol import rig_endpoints
    (tmp_path / "sub").mkdir()
    src = rig_path("cnc-virtual").read_text().replace('name = "cnc-virtual"', 'name = "my-cnc"')
    (tmp_path / "sub" / "my-cnc.toml").write_text(src)
    monkeypatch.chdir(tmp_path)
    assert load_rig("sub/my-cnc.toml").name == "my-cnc"
    assert "my-cnc" in rig_endpoints("sub/my-cnc.toml").control
    monkeypatch.chdir(tmp_path / "sub")
    assert load_rig("my-cnc.toml").name == "my-cnc" and load_rig("./my-cnc.toml").name == "my-cnc"
    with pytest.raises(ConfigError, match="my-cnc2.toml"):
        load_rig("my-cnc2.toml")
