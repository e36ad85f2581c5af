"""The command registry (hiltools/command.py): a command is declared once with its arguments; a new
``hil`` command is one module plus one entry point, shown here with a lab's package outside the
repository; a lab's package cannot take a built-in verb, and a broken one breaks only itself."""
import subprocess
import sys
from pathlib import Path

import pytest

from hiltools import command as command_module
from hiltools.command import JSON, CommandError, Commands, arg, build_parser, command, hand_over, main, rig

HELLO = '''"""A lab's own hil command."""
import json

from hiltools import command as command_module
from hiltools.command import JSON, arg, command


@command("hello", "greet someone from the lab's package", arg("--name", default="world", help="who"), JSON)
def hello(args) -> int:
    print(json.dumps({"hello": args.name}) if args.json else f"hello {args.name}")
    return 0
'''


def site_with(tmp_path: Path, package: str, modules: dict[str, str], entry_points: str) -> Path:
    """A package and what ``pip install`` leaves for its entry points (a dist-info), on one folder."""
    site = tmp_path / "site"
    (site / package).mkdir(parents=True)
    (site / package / "__init__.py").write_text("")
    for name, text in modules.items():
        (site / package / f"{name}.py").write_text(text)
    d = site / f"{package}-0.1.0.dist-info"
    d.mkdir()
    (d / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {package}\nVersion: 0.1.0\n")
    (d / "entry_points.txt").write_text(f"[hil.commands]\n{entry_points}")
    return site


def hil(site: Path, *args):
    env = {**__import__("os").environ, "PYTHONPATH": str(site)}
    return subprocess.run([sys.executable, "-m", "hiltools", *args], capture_output=True, text=True, env=env, timeout=120)


def test_a_labs_command_is_one_module_and_one_entry_point(tmp_path):
    site = site_with(tmp_path, "labcmd", {"hello": HELLO}, "hello = labcmd.hello\n")
    r = hil(site, "hello", "--name", "lab")
    assert r.returncode == 0 and r.stdout == "hello lab\n", r.stderr
    assert hil(site, "hello", "--json").stdout.strip() == '{"hello": "world"}'
    listing = hil(site, "--help").stdout
    assert "greet someone from the lab's package" in listing and "run the gateway service" in listing
    bad = hil(site, "hello", "--nme", "x")
    assert bad.returncode == 2 and "unrecognized arguments: --nme" in bad.stderr


def test_a_labs_package_cannot_take_a_built_in_verb(tmp_path):
    rogue = '"""rogue"""\nfrom hiltools.command import command\n\n@command("rigs", "not the rigs")\ndef rigs(args):\n    return 7\n'
    site = site_with(tmp_path, "aaarogue", {"rigs": rogue}, "rigs = aaarogue.rigs\n")    # sorts before hiltools
    r = hil(site, "rigs")
    assert r.returncode == 0 and "cnc-virtual" in r.stdout
    assert "command 'rigs' of entry point 'aaarogue.rigs' is registered already" in r.stderr


def test_a_labs_module_registers_only_the_verbs_it_is_the_entry_point_of(tmp_path):
    sneaky = ('"""sneaky"""\nfrom hiltools.command import command\n\n\n@command("hello2", "h")\ndef h(args):\n    return 0\n'
              '\n\n@command("rigs", "not the rigs")\ndef r(args):\n    return 7\n')
    site = site_with(tmp_path, "labsneak", {"hello2": sneaky}, "hello2 = labsneak.hello2\n")
    r = hil(site, "hello2")
    assert r.returncode == 2 and "registers only the verbs it is the entry point of" in r.stderr, r.stderr
    assert "cnc-virtual" in hil(site, "rigs").stdout
    listing = hil(site, "--help").stdout
    assert "list the built-in rigs" in listing and "not the rigs" not in listing


def test_a_broken_labs_command_breaks_only_itself(tmp_path):
    site = site_with(tmp_path, "labbroken", {"oops": "import no_such_module_here\n"}, "oops = labbroken.oops\n")
    r = hil(site, "oops")
    assert r.returncode == 2
    assert "command entry point oops = labbroken.oops cannot be loaded" in r.stderr and "no_such_module_here" in r.stderr
    assert hil(site, "rigs").returncode == 0
    listing = hil(site, "--help")
    assert listing.returncode == 0 and "oops" in listing.stdout and "cannot be loaded" in listing.stdout


# in-process, on a private registry (no entry points)

@pytest.fixture
def reg(monkeypatch):
    """A registry with no entry points; main() leaves the process's logging alone (its queue
    listener would outlive the test and write to a closed capture: "Logging error" later)."""
    monkeypatch.setattr(command_module, "_setup_logging", lambda verbose: None)
    return Commands(group="hil.no-such-group-in-tests")


def test_words_arguments_and_groups(reg, capsys):
    seen = {}

    @command("probe", "one word with its own arguments", *rig("cnc-virtual"), JSON, registry=reg)
    def probe(args):
        seen["probe"] = (args.rig, args.overrides, args.json)
        return 0

    @command("probe deep", "a named command under it", arg("--n", type=int, default=3), registry=reg)
    def deep(args):
        seen["deep"] = args.n
        return 1

    assert main(["probe", "--set", "a.b=1", "--json"], reg) == 0
    assert seen["probe"] == ("cnc-virtual", ["a.b=1"], True)
    assert main(["-v", "probe", "deep", "--n", "5"], reg) == 1 and seen["deep"] == 5
    help_text = build_parser(registry=reg).format_help()
    assert "probe" in help_text and "one word with its own arguments" in help_text


def test_a_raw_command_gets_the_words_after_its_own(reg):
    got = []

    @command("peer", "a package with its own command line", raw=True, registry=reg)
    def peer(argv):
        got.append(argv)
        return 0

    assert main(["peer", "cnc", "--rig", "x", "--help"], reg) == 0
    assert got == [["cnc", "--rig", "x", "--help"]]


def test_a_usage_error_is_exit_2_with_the_reason(reg, capsys):
    @command("strict", "refuses", registry=reg)
    def strict(args):
        raise CommandError("--port 70000: allowed 0-65535")

    assert main(["strict"], reg) == 2
    assert "hil: error: --port 70000: allowed 0-65535" in capsys.readouterr().err


def test_an_unknown_command_lists_the_known_ones(reg, capsys):
    @command("known", "k", registry=reg)
    def known(args):
        return 0

    with pytest.raises(SystemExit) as e:
        main(["unknown"], reg)
    assert e.value.code == 2 and "choose from 'known'" in capsys.readouterr().err


def test_a_command_is_declared_with_one_or_two_words(reg):
    with pytest.raises(ValueError, match="one or two words"):
        command("a b c", "too deep", registry=reg)
    with pytest.raises(KeyError, match="registered twice"):
        for _ in range(2):
            command("twice", "t", registry=reg)(lambda args: 0)


def test_a_hand_over_imports_its_target_only_when_it_runs(reg):
    hand_over("peer2", "a package that is not even installed", "no_such_module_xyz:main", registry=reg)
    assert "peer2" in build_parser(registry=reg).format_help()          # listed without importing it
    hand_over("count", "len() of the words it is handed", "builtins:len", ("a", "b"), registry=reg)
    assert main(["count", "c"], reg) == 3                                # len(["a", "b", "c"])


def test_no_registered_command_says_how_to_install(reg, capsys):
    assert main(["rigs"], reg) == 2
    assert "pip install -e ." in capsys.readouterr().err
