"""The driver layer: the wire schema (``rig.dbc``), the transports, and one driver per signal kind.

Imports only python-can, cantools and pyzmq (and the standard library). Units at this layer's
edges: counts and codes on the wire, mm, mm/s, N and V above it.
"""
from hilconf.deferred import keep_out

keep_out()              # before python-can is imported: its MF4 support would import asammdf (~1.2 s)

from .build import DRIVER_KINDS, DriverSet, DriverSpecs, parse_drivers  # noqa: E402
from .dac import Dac, DacBank, DacConfig, DacOutput
from .dispatch import BUS_SCOPE, FrameDispatcher
from .dynamometer import Dynamometer, DynamometerConfig
from .encoder import CNC_RESOLUTION_MM, Encoder, EncoderConfig
from .errors import (REJECT_REASONS, ConfigError, DriverError, EncodeError, FrameError, SchemaError,
                     TransportError)
from .load_cell import LoadCell, LoadCellConfig
from .pmac import PmacFeed, PmacFeedConfig
from .schema import DEFAULT_DBC, SYNC_ID, MessageCodec, Schema, load_schema

__all__ = [
    "DRIVER_KINDS", "DriverSet", "DriverSpecs", "parse_drivers", "Dac", "DacBank", "DacConfig", "DacOutput",
    "BUS_SCOPE", "FrameDispatcher", "Dynamometer", "DynamometerConfig", "CNC_RESOLUTION_MM", "Encoder",
    "EncoderConfig", "REJECT_REASONS", "ConfigError", "DriverError", "EncodeError", "FrameError", "SchemaError",
    "TransportError", "LoadCell", "LoadCellConfig", "PmacFeed", "PmacFeedConfig", "DEFAULT_DBC", "SYNC_ID",
    "MessageCodec", "Schema", "load_schema",
]
