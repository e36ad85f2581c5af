"""Physical constants the packages share (one definition, imported by the controllers, the
gateway's interlocks and the virtual devices alike)."""

#: Standard atmospheric pressure, MPa: the paste's gauge zero (Paper III's absolute pressures).
P_ATM_MPA = 0.101325
