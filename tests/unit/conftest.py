import pytest

from gateway.config import load_rig


@pytest.fixture
def cnc(schema):
    """The CNC rig's freshly built drivers (a test module may define its own ``cnc``)."""
    return load_rig("cnc-virtual").drivers.build(schema)


@pytest.fixture
def fef(schema):
    """The FEF rig's freshly built drivers."""
    return load_rig("fef-virtual").drivers.build(schema)
