"""The built-in ``hil`` commands, one module per topic; each is an entry point of group
``hil.commands`` in ``pyproject.toml`` (``VERB = "hiltools.commands.MODULE"``), imported only when
its verb is given."""
