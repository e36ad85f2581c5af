"""The import rules (README, Architecture; docs/architecture.md): controllers never import the gateway,
drivers or virtual_hw, only the link's contract (hillink) and the leaf (hilconf); and the rest."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

#: package -> top-level project packages it must not import
FORBIDDEN = {
    "controllers": {"gateway", "drivers", "virtual_hw", "experiments", "hiltools"},
    "drivers": {"hillink", "gateway", "controllers", "virtual_hw", "experiments", "hiltools"},
    "virtual_hw": {"hillink", "gateway", "controllers", "experiments", "hiltools"},
    "gateway": {"controllers", "virtual_hw", "experiments", "hiltools"},
    # the experiments use the tools (launch, records) but never the command line (below)
    "experiments": {"virtual_hw"},
    # the link's contract, both ends of it: the protocol, Sample and RigInfo, the lane, the client
    "hillink": {"drivers", "gateway", "controllers", "virtual_hw", "experiments", "hiltools"},
    # the leaf package every side may import: settings with units and ranges, registries
    "hilconf": {"hillink", "drivers", "gateway", "controllers", "virtual_hw", "experiments", "hiltools"},
    # the user's tools sit above the service they drive: launch, records, scope, bench, ...; the
    # command line (hiltools.command, hiltools.commands) on top of everything
    "hiltools": set(),
}


def test_nothing_imports_the_command_line_and_the_tools_drive_only_the_service():
    """Two layers in hiltools: the command line (``hiltools.command``, ``hiltools.commands``) on top of
    everything, imported by nothing; the tools (launch, records, scope, benches, fuzz) above the
    service they drive, imported by the experiments, importing no experiment, controller or virtual
    device (they start those as processes). Relative imports count (the module graph resolves them)."""
    graph = module_graph()
    top = lambda m: m in ("hiltools.command", "hiltools.__main__") or m.startswith("hiltools.commands")  # noqa: E731
    bad = [f"{m} imports {t}" for m, ts in graph.items() if not top(m) for t in ts if top(t)]
    bad += [f"{m} imports {t}" for m, ts in graph.items() if m.startswith("hiltools.") and not top(m)
            for t in ts if t.split(".")[0] in ("experiments", "controllers", "virtual_hw")]
    assert bad == []
    from_tool = {"hiltools.launch": {"hiltools.commands.status"}, "hiltools.commands.status": set()}
    assert [m for m, ts in from_tool.items() if not top(m) for t in ts if top(t)] == ["hiltools.launch"]


def imported_packages(source: str) -> set[str]:
    tops = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            tops |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            tops.add(node.module.split(".")[0])
        elif isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", "")) in ("import_module", "__import__"):
            if node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
                tops.add(node.args[0].value.split(".")[0])
    return tops


def violations(package: str) -> list[str]:
    bad = []
    for p in sorted((ROOT / package).rglob("*.py")):
        hit = imported_packages(p.read_text()) & FORBIDDEN[package]
        if hit:
            bad.append(f"{p.relative_to(ROOT)} imports {', '.join(sorted(hit))}")
    return bad


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_respects_the_import_rules(package):
    assert (ROOT / package / "__init__.py").exists()
    assert violations(package) == []


@pytest.mark.parametrize("src", ["import drivers", "from gateway.config import load_rig", "from drivers.encoder import Encoder", "import virtual_hw.cnc as c",
                                 "from virtual_hw import cnc", "importlib.import_module('drivers.dac')",
                                 "def f():\n    import drivers.schema\n"])
def test_the_checker_catches_every_spelling(src):
    assert imported_packages(src) & FORBIDDEN["controllers"]


def test_the_checker_accepts_the_allowed_imports():
    assert not imported_packages("import numpy\nfrom hillink.protocol import Sample\nfrom . import x\n") & FORBIDDEN["controllers"]


def test_the_drivers_keep_python_cans_mf4_support_and_its_pandas_out():
    """python-can imports asammdf (pandas, sympy: ~1.2 s) at `import can` for an MF4 log format
    the project does not write; every gateway and device process would pay it (hilconf.deferred).
    The record export still gets the real asammdf."""
    import subprocess
    import sys
    code = ("import sys, drivers, can, cantools; heavy = [m for m in ('pandas', 'sympy') if m in sys.modules];"
            "print(heavy, sys.modules.get('asammdf', 0) is None)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True).stdout
    assert out.strip() == "[] True", out
    code = "import drivers; from hilconf import deferred; print(deferred.load('asammdf').MDF.__name__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True).stdout
    assert out.strip() == "MDF", out


PACKAGES = ("hilconf", "hillink", "drivers", "gateway", "virtual_hw", "controllers", "experiments", "hiltools")


def module_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports, anywhere in it (a function-level import is an import
    too: it hides a circle from Python, not from the design)."""
    mods = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            rel = p.relative_to(ROOT).with_suffix("")
            name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
            mods[name] = p
    graph = {}
    for name, p in mods.items():
        here = name if p.name == "__init__.py" else name.rpartition(".")[0]
        out = set()
        for node in ast.walk(ast.parse(p.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = here.split(".")
                    parts = parts[:len(parts) - node.level + 1]
                    base = ".".join(parts + ([node.module] if node.module else []))
                targets = [base] + [f"{base}.{a.name}" for a in node.names]
            for t in targets:
                while t and t not in mods:
                    t = t.rpartition(".")[0]
                if t and t != name and not name.startswith(t + ".") and not t.startswith(name + "."):
                    out.add(t)                   # (a package and its own modules: not a circle of the design)
        graph[name] = out
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_module_imports_itself_round_a_circle():
    """No circle of imports among the project's modules, counting those inside functions."""
    assert cycles(module_graph()) == []


def test_the_circle_check_sees_a_function_level_circle():
    g = {"a.x": {"a.y"}, "a.y": {"a.z"}, "a.z": {"a.x"}, "a.w": {"a.x"}}
    assert cycles(g) == [["a.x", "a.y", "a.z"]]


def function_level_imports(source: str, name: str = "<src>") -> list[str]:
    """Every import of a project module inside a function (``line: module``)."""
    found = []
    for fn in ast.walk(ast.parse(source)):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(fn):
                if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").split(".")[0] in PACKAGES):
                    found.append(f"{name}:{node.lineno}: {'.' * node.level}{node.module or ''}")
                elif isinstance(node, ast.Import) and any(a.name.split(".")[0] in PACKAGES for a in node.names):
                    found.append(f"{name}:{node.lineno}: {', '.join(a.name for a in node.names)}")
    return sorted(set(found))


def test_no_project_module_is_imported_inside_a_function():
    """A module's project imports are at its top, where a reader sees what it depends on (and the
    circle check above sees them as Python does). The heavy third-party libraries (torch, CasADi,
    Dask, matplotlib in a process that may not plot) stay inside the functions that use them; no
    project module imports one at its top where a light process imports it (README, Architecture)."""
    bad = []
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            bad += function_level_imports(p.read_text(), str(p.relative_to(ROOT)))
    assert bad == []


def test_the_function_level_check_sees_every_spelling():
    src = ("def f():\n    if x:\n        from .contour import run\n"
           "def g():\n    import hiltools.records\n"
           "def h():\n    from gateway.config import load_rig\n"
           "def ok():\n    import numpy\n    from tqdm import tqdm\n")
    assert [s.split(": ", 1)[1] for s in function_level_imports(src)] == [".contour", "hiltools.records", "gateway.config"]


@pytest.mark.parametrize("code", ["import gateway.service", "import virtual_hw.__main__",
                                  "from controllers.registry import discover; discover()",
                                  "from experiments.registry import discover; discover()",
                                  "import hiltools.commands.service, hiltools.commands.rigs, hiltools.commands.status, "
                                  "hiltools.commands.identify, hiltools.commands.bench"])
def test_the_processes_do_not_load_the_heavy_libraries_at_import(code):
    """torch, CasADi, Dask and matplotlib are imported inside the functions that use them: the
    gateway, a device node, a controller's start and `hil rigs` do not pay for them."""
    import subprocess
    import sys
    probe = f"import sys; {code}; print([m for m in ('torch', 'casadi', 'dask', 'distributed', 'matplotlib') if m in sys.modules])"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_hil_control_loads_neither_the_wire_nor_the_virtual_devices_nor_the_gateway():
    """``hil control`` runs the controller in its own process: up to the hand-over it imports the
    command line and the controllers' entry, never drivers (python-can), virtual_hw or gateway."""
    import subprocess
    import sys
    probe = ("import sys; from hiltools.command import COMMANDS; COMMANDS.verb('control'); import controllers.__main__; "
             "print(sorted({m.split('.')[0] for m in sys.modules} & {'drivers', 'can', 'cantools', 'virtual_hw', 'gateway'}))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


#: the functions allowed over :data:`MAX_FUNCTION_LINES`, each with the reason in its docstring
LONG_FUNCTIONS = {("controllers/gcode.py", "read")}
MAX_FUNCTION_LINES = 60


def long_functions(source: str, name: str = "<src>") -> list[tuple[str, str, int]]:
    """(file, function, lines) of every function over :data:`MAX_FUNCTION_LINES` lines (``ast``)."""
    return [(name, fn.name, fn.end_lineno - fn.lineno + 1) for fn in ast.walk(ast.parse(source))
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)) and fn.end_lineno - fn.lineno + 1 > MAX_FUNCTION_LINES]


def test_no_function_is_over_60_lines_but_the_g_code_reader():
    found = []
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            found += long_functions(p.read_text(), str(p.relative_to(ROOT)))
    assert [f for f in found if f[:2] not in LONG_FUNCTIONS] == []
    for path, fn in LONG_FUNCTIONS:      # an allowed one says why
        tree = ast.parse((ROOT / path).read_text())
        doc = next(ast.get_docstring(n) for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and n.name == fn)
        assert "One function on purpose" in doc


def test_the_length_check_counts_a_long_function():
    src = "def short():\n    return 1\n\n\ndef long():\n" + "    x = 1\n" * 61
    assert long_functions(src) == [("<src>", "long", 62)]


def test_a_lab_controller_written_against_gateway_protocol_still_runs_and_is_told_where_it_moved():
    import importlib
    import sys
    sys.modules.pop("gateway.protocol", None)
    with pytest.warns(DeprecationWarning, match="moved to hillink.protocol"):
        old = importlib.import_module("gateway.protocol")
    from hillink import protocol
    assert old.Sample is protocol.Sample and old.RigInfo is protocol.RigInfo
    assert old.ControllerLink is protocol.GatewayClient
