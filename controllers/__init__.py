"""Controller algorithms and the controller-process runner.

Imports ``hillink.protocol`` only (plus numpy, scipy, torch): never ``drivers`` or ``virtual_hw``,
so the same controller runs against a simulated or a real rig. ``tests/unit/test_imports.py``
enforces this.
"""
