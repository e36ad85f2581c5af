"""The gateway service: the rig as the gateway reads it, the sample clocks, the gateway's end of the
controller link, safety, recording. It imports ``drivers``, ``hillink`` and ``hilconf`` (never
``virtual_hw``, ``controllers`` or the tools that drive it, ``hiltools``)."""
__version__ = "0.1.0"
