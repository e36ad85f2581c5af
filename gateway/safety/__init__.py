"""The safety supervisor: it stands between the controller and the actuators.

Every sample, after the measurements are in and before the command goes out, the supervisor

1. counts how long each input has been silent (:meth:`SafetySupervisor.observe_inputs`);
2. runs the rig's **interlocks**, one module each here (its settings beside it), one per
   ``[safety.<name>]`` table (its ``kind`` chooses the class, :data:`INTERLOCKS`), each reading its
   own bounded settings, checking one rule, latching one fault kind and naming its safe action:

   ``force_limit``   a force input (load cell, or a dynamometer component) above ``max_N``, or,
                     with a stopping model, a force that *stopping now would reach* above it; the
                     safe action is to retract (``retract_V`` until the force is below
                     ``release_N``, then the safe value);
   ``speed_limit``   the vector speed of encoder axes, or a PMAC table feed, above ``max_mm_s``;
   ``soft_limits``   an axis outside its travel: everything stops; after a reset, a command that
                     would drive that axis further out is refused until it is back inside;
   ``stale_inputs``  an input silent for its ``stale_after_samples``: the outputs it feeds go safe;
   ``watchdog``      no valid command for ``samples`` samples: every output safe;
   ``controller_error`` the controller failed (said so in its bye) or commanded a value that is not
                     finite: every output safe;
   ``recorder``      the record cannot be written (a full disk): recording stopped, every output
                     safe (``stop_outputs``);
   ``slew_limit``    optional: each limited output moves at most ``max_V_per_s`` x T an update
                     (another fault's safe action is never slowed); with ``latch_after_reversals``,
                     a command chattering against it latches it (limited outputs ramp to safe);
   ``bus_intrusion`` a frame on an id only the gateway sends (SYNC, a command) that it did not
                     send (:meth:`drivers.dispatch.FrameDispatcher.guard`): every output safe in
                     the same sample; a reset clears it after ``quiet_samples`` without one;
   ``unclean_restart`` the gateway before this one did not end cleanly (``--state-dir``): every
                     output safe until a reset;
   ``can_bus``       the CAN controller's state: error-passive is a ``bus_state`` event; bus-off
                     latches ``bus_off``, every output safe, and the bus restarts by ``restart``;

3. checks the command: a non-finite value is refused and the safe value applied; values are clamped
   to the DAC limits (+-10 V); a missing command holds the last one for ``hold_command_samples``
   (5), then the outputs ramp to safe at ``resume_slew_V_per_s``; the watchdog latches later;
4. holds the outputs of every latched fault at their safe action;
5. **resumes bumplessly**: an output released by a reset starts from what was applied (its safe
   value) and is slew-limited to ``resume_slew_V_per_s`` until it meets the request; the next
   sample tells the controller ``resumed`` so it re-initialises its state.

Latched faults hold until ``reset()`` (``hil reset``) clears them; a fault whose cause is still
present, or whose kind the rig does not allow to clear (``[safety] resettable``), stays. Every
intervention is an :class:`Event`, made on transitions, never per sample.

A new interlock is one module with ``@interlock("kind", Settings)`` on its class (:mod:`.base`):
a built-in one is imported below; a lab's is an entry point of group ``hil.interlocks``.
"""
from __future__ import annotations

# the built-in interlocks, in the order their fault bits are given (the record's faults word)
from . import watchdog, stale_inputs, force_limit, speed_limit, soft_limits, bus_intrusion  # noqa: F401, I001
from . import controller_error, recorder_fault  # noqa: F401, I001  (after: their bits are the next ones)
from . import slew_limit  # noqa: F401, I001  (after: its bit is the next one)
from . import can_bus, unclean_restart  # noqa: F401, I001  (after: their bits are the next ones)
from .base import ENTRY_POINTS, FAULT_BITS, INTERLOCKS, Fault, Interlock, RigIO, fault_kinds, interlock
from .force_limit import FORCE_COMPONENTS, ForceLimit, ForceLimitSettings, StoppingModel
from .supervisor import (QUIET_KINDS, ROUTINE_KINDS, Event, InterlockSpec, SafetyConfig, SafetySupervisor,
                         event_kinds, load_entry_points)
from .watchdog import DEFAULT_WATCHDOG_SAMPLES

#: the built-in fault kinds, in bit order (a lab's interlocks add theirs after: :func:`fault_kinds`)
FAULT_KINDS = fault_kinds()

__all__ = ["ENTRY_POINTS", "FAULT_BITS", "FAULT_KINDS", "INTERLOCKS", "Fault", "Interlock", "RigIO", "fault_kinds",
           "interlock", "FORCE_COMPONENTS", "ForceLimit", "ForceLimitSettings", "StoppingModel", "QUIET_KINDS",
           "ROUTINE_KINDS", "Event", "InterlockSpec", "SafetyConfig", "SafetySupervisor", "event_kinds",
           "load_entry_points", "DEFAULT_WATCHDOG_SAMPLES"]
