"""The user's tools: the ``hil`` command line (:mod:`hiltools.command`, the registry; one module per
topic in :mod:`hiltools.commands`). It sits above everything it drives: nothing in the project
imports it (``tests/unit/test_imports.py``)."""
