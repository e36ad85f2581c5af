"""Moved to :mod:`hillink.protocol` (the controller link's contract has its own package; the
controller's end of the link is ``GatewayClient``, formerly ``ControllerLink``). This module
re-exports it with a DeprecationWarning so that a lab's controller written against
``gateway.protocol`` keeps running; it goes in the release after next."""
import warnings

from hillink.protocol import *  # noqa: F401,F403  (the old names, all of them)
from hillink.protocol import GatewayClient as ControllerLink  # noqa: F401

warnings.warn("gateway.protocol moved to hillink.protocol (and ControllerLink, the controller's end, is "
              "hillink.protocol.GatewayClient): import it from there", DeprecationWarning, stacklevel=2)
