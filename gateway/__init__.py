"""The gateway service: rig descriptions, sample clocks, controller link, safety, recording.

Imports ``drivers`` only (never ``virtual_hw`` or ``controllers``).
"""
__version__ = "0.1.0"
