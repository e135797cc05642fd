"""The control cycle shared by ``sim``, ``run`` (the service) and ``replay``.

Public API (docs/design.md "Cycle"; the service, the logger and replay code against exactly
this):

    spec = CycleSpec(gains=..., controller=ControllerConfig(...), ...)   # frozen
    inbox = GoalInbox()                       # inbox.put(request, ticket) from any thread
    cycle = Cycle(spec, hardware, clock, sinks, inbox)   # hardware: gimbal_rt.hardware.Hardware
    cycle.run(n_cycles, stop)                 # or cycle.step(); cycle.status() from any thread

Modules: ``record`` (row layout, CycleRecord), ``events`` (Event), ``inbox`` (GoalInbox,
Ticket), ``lifecycle`` (State), ``clock`` (LockstepClock, RealtimeClock), ``timing``
(TimingStats), ``phase``, ``cpu``, ``gate`` (the real-time clock's helpers),
``sinks`` (Sink, RecordSink, CallbackSink, EventList), ``spec`` (CycleSpec), ``cycle`` (Cycle).
Must not import drive_emulator or anything under gimbal_rt.sim.
"""

from gimbal_rt.cycle.clock import Clock, LockstepClock, RealtimeClock
from gimbal_rt.cycle.cycle import Controller, Cycle
from gimbal_rt.cycle.events import EVENT_KINDS, Event
from gimbal_rt.cycle.inbox import COMMANDS, GoalInbox, Ticket
from gimbal_rt.cycle.lifecycle import STATE_CODES, State, state_from_code
from gimbal_rt.cycle.record import COLUMNS, FIELDS, NCOL, CycleRecord, column_index, field_slice
from gimbal_rt.cycle.sinks import CallbackSink, EventList, RecordSink, Sink
from gimbal_rt.cycle.spec import CycleSpec, ScheduledGoal, SetpointStep, SineRef
from gimbal_rt.cycle.timing import TimingStats

__all__ = [
    "COLUMNS", "COMMANDS", "EVENT_KINDS", "FIELDS", "NCOL", "STATE_CODES", "CallbackSink",
    "Clock", "Controller", "Cycle", "CycleRecord", "CycleSpec", "Event", "EventList",
    "GoalInbox", "LockstepClock", "RealtimeClock", "RecordSink", "ScheduledGoal",
    "SetpointStep", "SineRef", "Sink", "State", "Ticket", "TimingStats", "column_index",
    "field_slice", "state_from_code",
]
