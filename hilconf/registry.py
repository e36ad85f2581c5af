"""A registry: names -> things (controllers, machines, experiments), filled by the modules that
define them. A new one is one module and one ``@REGISTRY.register("name")``; the command line,
``--help`` and the tests read the registry, so nothing else needs editing.

Entries may also be registered lazily as ``"package.module:attr"`` strings (imported on first use),
so a heavy module (torch, CasADi) costs nothing until its entry is asked for. A lab's own package
adds entries the way python-can finds its interfaces: an entry point in its ``pyproject.toml``
(``[project.entry-points."hil.controllers"] my-ctl = "mylab.ctl:MyCtl"``), read by
:meth:`Registry.entry_points`.
"""
from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable, Iterator
from typing import Any


class RegistryError(KeyError):
    """An unknown or duplicate name; the message says which names exist."""

    def __str__(self) -> str:
        return str(self.args[0])


class Registry:
    def __init__(self, kind: str):
        self.kind = kind
        self._items: dict[str, Any] = {}
        self._help: dict[str, str] = {}
        self._discovered: set[str] = set()
        self.clashes: list[str] = []       # entry points refused because their name was taken

    def register(self, name: str, help: str = "") -> Callable[[Any], Any]:
        """Decorator: ``@CONTROLLERS.register("pid")`` on a class or function."""
        def deco(obj: Any) -> Any:
            self.add(name, obj, help)
            return obj
        return deco

    def add(self, name: str, obj: Any, help: str = "") -> None:
        """Register ``obj`` (or a ``"module:attr"`` string, imported on first use) as ``name``."""
        if name in self._items and self._items[name] is not obj and not _is(obj, self._items[name]):
            raise RegistryError(f"{self.kind} {name!r} is registered twice")
        self._items[name] = obj
        self._help[name] = help or _first_line(obj)

    def get(self, name: str) -> Any:
        try:
            obj = self._items[name]
        except KeyError:
            raise RegistryError(f"no {self.kind} {name!r}; known: {', '.join(self.names()) or '(none)'}") from None
        if isinstance(obj, str):
            mod, _, attr = obj.partition(":")
            try:
                obj = getattr(importlib.import_module(mod), attr)
            except (ImportError, AttributeError) as exc:
                raise RegistryError(f"{self.kind} {name!r} ({obj}) cannot be loaded: {type(exc).__name__}: {exc}") from exc
            self._items[name] = obj
            if not self._help[name]:
                self._help[name] = _first_line(obj)
        return obj

    def discover(self, package: str, skip: tuple[str, ...] = ()) -> "Registry":
        """Import every module of ``package`` and of its sub-packages (once) but ``skip`` (names
        of its own modules), so each registers its entries."""
        if package not in self._discovered:
            pkg = importlib.import_module(package)
            for m in pkgutil.iter_modules(pkg.__path__):
                if m.name not in skip:
                    importlib.import_module(f"{package}.{m.name}")
                    if m.ispkg:
                        self.discover(f"{package}.{m.name}")
            self._discovered.add(package)
        return self

    def entry_points(self, group: str) -> "Registry":
        """Add every entry point of ``group`` (installed packages' ``name = "module:attr"``) lazily,
        once. A name already registered by another thing keeps it (a lab's package cannot replace a
        built-in entry): the clash goes to :attr:`clashes`, for the command line to say."""
        key = f"entry-points:{group}"
        if key not in self._discovered:
            self._discovered.add(key)
            for ep in entry_points_of(group):
                if ep.name in self._items and not _is(self._items[ep.name], ep.value):
                    # the registered one keeps the name; the clash is said (``clashes``), not fatal to the rest
                    self.clashes.append(f"{self.kind} {ep.name!r} of entry point {ep.value!r} (group {group}) is "
                                        f"registered already, by {_where(self._items[ep.name])}; ignored: give it "
                                        "another name")
                    continue
                self.add(ep.name, ep.value)
        return self

    def help(self, name: str) -> str:
        return self._help.get(name, "")

    def names(self) -> list[str]:
        return sorted(self._items)

    def __contains__(self, name: object) -> bool:
        return name in self._items

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __len__(self) -> int:
        return len(self._items)


def entry_points_of(group: str) -> list:
    """The installed packages' entry points of ``group``, sorted by name and value (so what they
    register, fault bits included, does not depend on the order a folder lists its files in)."""
    from importlib.metadata import entry_points
    return sorted(entry_points(group=group), key=lambda e: (e.name, e.value))


def load_entry_point(ep, kind: str) -> Any:
    """``ep.load()`` (a module that registers itself on import, or ``module:attr``); a failure is a
    :class:`RegistryError` that names the entry point and the package's error."""
    try:
        return ep.load()
    except Exception as exc:
        raise RegistryError(f"{kind} entry point {ep.name} = {ep.value} cannot be loaded: "
                            f"{type(exc).__name__}: {exc}") from exc


def _where(obj: Any) -> str:
    """``"module:attr"`` of a registered thing (or the lazy string itself)."""
    return obj if isinstance(obj, str) else f"{getattr(obj, '__module__', '?')}:{getattr(obj, '__qualname__', '?')}"


def _is(a: Any, b: Any) -> bool:
    """Whether two registrations name the same thing (a lazy ``"module:attr"`` and what it imports:
    a lab's class that registers itself when its entry point imports it)."""
    return a is b or _where(a) == _where(b)


def _first_line(obj: Any) -> str:
    if isinstance(obj, str):
        return ""
    doc = getattr(obj, "__doc__", None) or ""
    return doc.strip().splitlines()[0].rstrip(".") if doc.strip() else ""
