"""The controller link's contract, the one thing a controller process and the gateway share: the
versioned message protocol (msgpack over ZeroMQ), the sample and rig descriptions it carries
(:class:`~hillink.protocol.Sample`, :class:`~hillink.protocol.RigInfo`), the endpoints, the
shared-memory lane, the client end (:class:`~hillink.protocol.GatewayClient`) and the client's
CURVE keys. It imports only :mod:`hilconf` of the project (``tests/unit/test_imports.py``)."""
