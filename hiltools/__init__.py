"""The user's tools, in two layers: the tools (:mod:`~hiltools.launch`, :mod:`~hiltools.records`,
:mod:`~hiltools.scope`, the benches, :mod:`~hiltools.fuzz`, ...) above the service they drive,
used by the experiments; and the ``hil`` command line (:mod:`hiltools.command`, the registry; one
module per topic in :mod:`hiltools.commands`) on top of everything, imported by nothing
(``tests/unit/test_imports.py``)."""
