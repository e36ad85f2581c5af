"""The gateway service: rig descriptions, (to come) sample clock, controller link, safety, recording.

Imports ``drivers`` only (never ``virtual_hw`` or ``controllers``).
"""
__version__ = "0.1.0"
