"""The leaf package every side may import: settings declared once with units and ranges
(:mod:`hilconf.settings`) and name registries (:mod:`hilconf.registry`). It imports only the
standard library (``tests/unit/test_imports.py`` checks it)."""
from .registry import Registry, RegistryError, entry_points_of, load_entry_point
from .settings import SettingsError, derived, describe, help_text, load, parse_pairs, setting

__all__ = ["Registry", "RegistryError", "entry_points_of", "load_entry_point", "SettingsError", "derived", "describe", "help_text", "load", "parse_pairs", "setting"]
