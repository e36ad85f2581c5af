"""A registry: names -> things (controllers, machines, experiments), filled by the modules that
define them. A new one is one module and one ``@REGISTRY.register("name")``; the command line,
``--help`` and the tests read the registry, so nothing else needs editing.

Entries may also be registered lazily as ``"package.module:attr"`` strings (imported on first use),
so a heavy module (torch, CasADi) costs nothing until its entry is asked for.
"""
from __future__ import annotations

import importlib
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

    def register(self, name: str, help: str = "") -> Callable[[Any], Any]:
        """Decorator: ``@CONTROLLERS.register("pid")`` on a class or function."""
        def deco(obj: Any) -> Any:
            self.add(name, obj, help)
            return obj
        return deco

    def add(self, name: str, obj: Any, help: str = "") -> None:
        """Register ``obj`` (or a ``"module:attr"`` string, imported on first use) as ``name``."""
        if name in self._items and self._items[name] is not obj:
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
            obj = getattr(importlib.import_module(mod), attr)
            self._items[name] = obj
            if not self._help[name]:
                self._help[name] = _first_line(obj)
        return obj

    def discover(self, package: str, skip: tuple[str, ...] = ()) -> "Registry":
        """Import every module of ``package`` (once) but ``skip``, so each registers its entries."""
        if package not in self._discovered:
            import pkgutil
            pkg = importlib.import_module(package)
            for m in pkgutil.iter_modules(pkg.__path__):
                if m.name not in skip:
                    importlib.import_module(f"{package}.{m.name}")
            self._discovered.add(package)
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


def _first_line(obj: Any) -> str:
    if isinstance(obj, str):
        return ""
    doc = getattr(obj, "__doc__", None) or ""
    return doc.strip().splitlines()[0].rstrip(".") if doc.strip() else ""
