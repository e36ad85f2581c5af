"""Paper I's controller against the virtual CNC's axes in one process (no gateway, no bus): the
rig description a controller is given, the signal index of a sample, and the two axes."""
from hillink.protocol import OutputInfo, RigInfo, SignalInfo
from virtual_hw.axis import FeedDriveAxis, FrictionParams
from virtual_hw.cnc import PAPER1_AXES

RIG = RigInfo("in-process", "cnc", 1e-3, "lockstep", (SignalInfo("x_mm", "mm"), SignalInfo("y_mm", "mm")),
              (OutputInfo("u_x", "V", -10, 10, 0), OutputInfo("u_y", "V", -10, 10, 0)))
INDEX = {"x_mm": 0, "y_mm": 1}


def paper1_axes(friction: bool = True) -> tuple[FeedDriveAxis, FeedDriveAxis]:
    """The x and y axes with Paper I's tau and K, the rig's default friction, T = 1 ms."""
    f = FrictionParams(enabled=friction)
    return (FeedDriveAxis(PAPER1_AXES["tau_x_s"], PAPER1_AXES["K_x"], 1e-3, f, 2),
            FeedDriveAxis(PAPER1_AXES["tau_y_s"], PAPER1_AXES["K_y"], 1e-3, f, 2))
