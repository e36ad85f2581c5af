"""The command registry: every ``hil VERB [NAME]`` declares itself, with its arguments, next to
the code it runs; the command line is built from the registry, so a new command is one module and
one registration.

A verb is registered in the entry-point group ``hil.commands`` as ``VERB = "module"`` (the
built-in ones in this project's ``pyproject.toml``, a lab's in its own); importing the module
registers its commands with :func:`command` (a module may serve several verbs of one topic)::

    @command("wire selftest", "two-process check of schema, transport and drivers",
             arg("--samples", type=int, default=500, help="samples (default 500)"), JSON)
    def selftest(args) -> int:
        ...

Only the module of the verb given is imported (``hil rigs`` does not load torch); ``hil --help``
imports them all to list them. The shared argument groups (:data:`RIG`, :func:`rig`, :data:`JSON`,
:data:`RUN`) are declared once, in :mod:`hilconf.arguments` (the other packages' parsers take them too). A command whose package has its own command line (``hil control``, the
experiments) is ``raw=True``: it is handed the words after its own, unparsed.

A command says a usage error by raising :class:`CommandError` (exit 2, ``hil: error: ...``);
exit codes: 0 success, 1 a check failed, 2 bad usage or configuration.
"""
from __future__ import annotations

import argparse
import atexit
import importlib
import logging.handlers
import os
import queue
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from hilconf import RegistryError, entry_points_of, load_entry_point
from hilconf.arguments import JSON, OVERRIDES, RIG, RUN, Arg, add, arg, rig

#: the entry-point group of the ``hil`` verbs: ``VERB = "module"``
ENTRY_POINTS = "hil.commands"
__all__ = ["Arg", "COMMANDS", "Command", "CommandError", "Commands", "JSON", "OVERRIDES", "RIG", "RUN", "arg", "build_parser",
           "command", "hand_over", "main", "rig", "verb_help"]
#: the package of the built-in commands' modules
BUILT_IN = "hiltools."


class CommandError(Exception):
    """A usage or configuration error a command found: printed as ``hil: error: ...``, exit 2."""


@dataclass
class Command:
    """``hil WORDS...``: its help, its arguments, what it runs (``run(args) -> exit code``, or with
    ``raw``, ``run(argv) -> exit code`` on the words after its own)."""
    words: tuple[str, ...]
    help: str
    run: Callable[..., int]
    arguments: tuple[Arg, ...] = ()
    raw: bool = False
    description: str = ""

    @property
    def name(self) -> str:
        return " ".join(self.words)


@dataclass
class Verb:
    """The commands of one ``hil VERB`` (its module's registrations)."""
    name: str
    help: str = ""
    commands: dict[tuple[str, ...], Command] = field(default_factory=dict)


class Commands:
    """The registry: verb -> its module (entry points, read without importing) -> its commands."""

    def __init__(self, group: str = ENTRY_POINTS):
        self.group = group
        self._modules: dict[str, Any] | None = None     # verb -> entry point
        self._verbs: dict[str, Verb] = {}
        self._loading: set[str] | None = None            # the verbs the module being imported may register
        self.clashes: list[str] = []

    def names(self) -> list[str]:
        """Every verb, from the installed entry points (no module imported)."""
        if self._modules is None:
            self._modules = {}
            # the built-in verbs first: a lab's package cannot take one's name (the clash is said)
            for ep in sorted(entry_points_of(self.group), key=lambda e: not e.value.startswith(BUILT_IN)):
                if ep.name in self._modules:
                    if self._modules[ep.name].value == ep.value:      # (the same package seen twice)
                        continue
                    self.clashes.append(f"command {ep.name!r} of entry point {ep.value!r} is registered already, "
                                        f"by {self._modules[ep.name].value}; ignored: give it another name")
                    continue
                self._modules[ep.name] = ep
        return sorted(set(self._modules) | set(self._verbs))

    def verb(self, name: str) -> Verb:
        """The verb's commands (its module imported on first use)."""
        if name not in self._verbs:
            if name not in self.names():
                known = ", ".join(self.names()) or "(none: is the hil-gateway package installed? pip install -e .)"
                raise RegistryError(f"no command {name!r}; known: {known}")
            ep = self._modules[name]
            self._loading = {v for v, e in self._modules.items() if e.value == ep.value}
            before = set(self._verbs)
            try:
                load_entry_point(ep, "command")
            except RegistryError:
                for half in set(self._verbs) - before:       # a module that failed half-way registers nothing
                    del self._verbs[half]
                raise
            finally:
                self._loading = None
            v = self._verbs.get(name)
            if v is None or not v.commands:
                raise RegistryError(f"command entry point {name} = {self._modules[name].value} registers no "
                                    f"`hil {name}` command (its module must use @command(\"{name} ...\"))")
        return self._verbs[name]

    def add(self, cmd: Command) -> None:
        if self._loading is not None and cmd.words[0] not in self._loading:
            raise RegistryError(f"`hil {cmd.name}` is registered by a module whose entry points name only "
                                f"{', '.join(sorted(self._loading))}: a module registers only the verbs it is the "
                                f"entry point of (add `{cmd.words[0]} = \"module\"` to its package's entry points)")
        v = self._verbs.setdefault(cmd.words[0], Verb(cmd.words[0]))
        if cmd.words in v.commands and v.commands[cmd.words].run is not cmd.run:
            raise RegistryError(f"command `hil {cmd.name}` is registered twice")
        v.commands[cmd.words] = cmd

    def raw_match(self, argv: list[str]) -> Command | None:
        """The raw command whose words begin ``argv`` (the longest), if any."""
        v = self.verb(argv[0])
        for n in range(len(argv), 0, -1):
            c = v.commands.get(tuple(argv[:n]))
            if c is not None and c.raw:
                return c
        return None


COMMANDS = Commands()


def command(words: str, help: str, *arguments: Arg | tuple[Arg, ...], raw: bool = False,
            description: str = "", registry: Commands | None = None) -> Callable[[Callable[..., int]], Callable[..., int]]:
    """Decorator: register the function as ``hil WORDS`` (one or two words) with its arguments
    (:func:`arg` or a group of them)."""
    split = tuple(words.split())
    if not 1 <= len(split) <= 2:
        raise ValueError(f"command words {words!r}: allowed one or two words (VERB [NAME])")
    flat: list[Arg] = [one for a in arguments for one in (a if isinstance(a, tuple) else (a,))]

    def deco(fn: Callable[..., int]) -> Callable[..., int]:
        (registry or COMMANDS).add(Command(split, help, fn, tuple(flat), raw, description or help))
        return fn
    return deco


def hand_over(words: str, help: str, target: str, prefix: tuple[str, ...] = (),
              registry: Commands | None = None) -> None:
    """``hil WORDS ...`` handed to another package's command line, ``target`` (``"module:main"``,
    imported only when the command runs, so listing the verb costs nothing): ``main([*prefix,
    *the words after WORDS])``, in this process."""
    mod, _, attr = target.partition(":")

    def run(argv: list[str]) -> int:
        return getattr(importlib.import_module(mod), attr)([*prefix, *argv])
    run.__qualname__ = f"hand_over[{target}]"
    command(words, help, raw=True, registry=registry)(run)


def verb_help(name: str, help: str, registry: Commands | None = None) -> None:
    """The help line of ``hil NAME`` when it has only named commands (``hil pmac start``)."""
    reg = registry or COMMANDS
    reg._verbs.setdefault(name, Verb(name)).help = help


def _add_commands(sub, v: Verb) -> None:
    """One verb's parser: its own arguments if it is one word, its names as sub-commands."""
    top = v.commands.get((v.name,))
    names = {w[1]: c for w, c in sorted(v.commands.items()) if len(w) == 2}
    vhelp = v.help or "commands: " + ", ".join(names)
    p = sub.add_parser(v.name, help=(top.help if top else vhelp), description=(top.description if top else vhelp),
                       add_help=not (top and top.raw))
    if top is not None:
        _fill(p, top)
    if names:
        nsub = p.add_subparsers(dest="name", required=top is None, metavar="NAME")
        for name, c in names.items():
            _fill(nsub.add_parser(name, help=c.help, description=c.description, add_help=not c.raw), c)


def _fill(p: argparse.ArgumentParser, c: Command) -> None:
    if c.raw:
        p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    add(p, *c.arguments)
    p.set_defaults(command=c)


def build_parser(verbs: list[str] | None = None, registry: Commands | None = None) -> argparse.ArgumentParser:
    """The parser of the given verbs (default: all of them, every module imported)."""
    reg = registry or COMMANDS
    ap = argparse.ArgumentParser(prog="hil", description="Hardware-in-the-loop gateway for manufacturing control research.",
                                 epilog="Exit codes: 0 success, 1 a check failed, 2 bad usage or configuration.")
    ap.add_argument("-v", "--verbose", action="store_true", help="log at DEBUG level")
    sub = ap.add_subparsers(dest="verb", required=True, metavar="COMMAND")
    for name in (reg.names() if verbs is None else verbs):
        try:
            v = reg.verb(name)
        except RegistryError as exc:
            if verbs is not None:
                raise
            sub.add_parser(name, help=f"(cannot be loaded: {exc})")     # the listing goes on without it
            continue
        _add_commands(sub, v)
    return ap


def main(argv: list[str] | None = None, registry: Commands | None = None) -> int:
    reg = registry or COMMANDS
    argv = list(sys.argv[1:] if argv is None else argv)
    verbose = False
    while argv[:1] in (["-v"], ["--verbose"]):
        verbose = True
        argv.pop(0)
    try:
        known = reg.names()
        if not known:
            print("hil: error: no command is registered: the hil-gateway package is not installed in this Python "
                  f"({sys.executable}); from the checkout: pip install -e . (again after pyproject.toml changed)",
                  file=sys.stderr)
            return 2
        for clash in reg.clashes:            # an installed package's entry point took a built-in verb's name
            print(f"hil: warning: {clash}", file=sys.stderr)
        if not argv or argv[0] not in known:
            build_parser(registry=reg).parse_args(argv)      # help, or argparse's error with every command listed
            return 2
        raw = reg.raw_match(argv)
        if raw is not None:
            return _guarded(raw.run, argv[len(raw.words):])
        args = build_parser([argv[0]], reg).parse_args(argv)
    except RegistryError as exc:        # a lab's command that cannot be loaded
        print(f"hil: error: {exc}", file=sys.stderr)
        return 2
    _setup_logging(verbose)
    return _guarded(args.command.run, args)


def _guarded(run: Callable[[Any], int], arg: Any) -> int:
    try:
        return run(arg)
    except BrokenPipeError:          # `hil rigs show ... | head`: the reader left; not an error of ours
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())   # no second error at exit
        except OSError:
            pass
        return 0
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        if not _usage_error(exc):
            raise
        print(f"hil: error: {exc}", file=sys.stderr)
        return 2


def _usage_error(exc: Exception) -> bool:
    """A command's CommandError, a RuntimeError, or the drivers' DriverError (bad rig, unreachable
    bus). The drivers are not imported for it: a ``hil control`` process never loads the wire, and
    where they were not imported, none of their errors can have been raised."""
    errors = sys.modules.get("drivers.errors")
    return isinstance(exc, (CommandError, RuntimeError)) or (errors is not None and isinstance(exc, errors.DriverError))


def _setup_logging(verbose: bool) -> None:
    """Log through a queue: the sample loop hands a record over and never waits on stderr."""
    q: queue.SimpleQueue = queue.SimpleQueue()
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    listener = logging.handlers.QueueListener(q, handler)
    listener.start()
    atexit.register(listener.stop)
    root = logging.getLogger()
    root.handlers[:] = [logging.handlers.QueueHandler(q)]
    root.setLevel(logging.DEBUG if verbose else logging.WARNING)
