"""Virtual device nodes that answer on the same wire as the real ones (the CNC and the FEF extruder).

Imports ``drivers`` for the wire schema only.
"""
