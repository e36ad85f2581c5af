import itertools
import os
import random
import tempfile

import pytest

from drivers.schema import load_schema

# Off-line artifacts (gain tables) go to a private cache for the whole run, never the user's
# ~/.cache/hil; set here, at import, so every process a test starts inherits it.
_CACHE = tempfile.TemporaryDirectory(prefix="hil-test-cache-")
os.environ["HIL_CACHE"] = _CACHE.name

_ports = itertools.count(random.Random(os.getpid()).randint(20000, 40000))


@pytest.fixture(scope="session")
def schema():
    return load_schema()


@pytest.fixture
def mcast():
    """A private udp_multicast group and port for one test (runs must not hear each other)."""
    port = next(_ports)
    group = f"239.74.{(port >> 8) & 0xFF}.{port & 0xFF or 1}"
    return group, port


@pytest.fixture
def shm_name():
    """A private shared-memory carrier name for one test."""
    return f"hil-test-{os.getpid()}-{next(_ports)}"


@pytest.fixture(params=["shm", "can"])
def private_bus(request, mcast, shm_name):
    """The --set values of a private bus for a virtual rig: its own shared-memory segment
    (``shm``, the virtual rigs' carrier) or the CAN stand-in on its own udp_multicast group
    (``can``, the python-can path a SocketCAN rig takes)."""
    from drivers.transport import can_standin
    return [f'transport.name="{shm_name}"'] if request.param == "shm" else can_standin(*mcast)


@pytest.fixture
def zmq_endpoints(tmp_path):
    return f"ipc://{tmp_path}/down", f"ipc://{tmp_path}/up"


def random_values(codec, rng):
    """Random physical values inside every signal's range, exactly representable on the wire."""
    out = []
    for s in codec.signals:
        raw = rng.randint(s.raw_lo, s.raw_hi)
        out.append(raw if s.is_integer else raw * s.scale + s.offset)
    return out
