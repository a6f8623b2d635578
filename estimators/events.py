"""What an estimator is told about a scenario's events: one explicit object, :class:`EventInfo`.

The harness builds it from the true scenario and the cell's event level; the true scenario
itself never reaches an estimator. Three levels:

- ``oracle``: the fault (its time, place and impedance) and its clearing, exactly as the
  simulator had them. The paper's world; a Kalman filter can model the fault-on network.
- ``breakers``: what a control centre really gets: each breaker operation that changes the
  topology, with its time (plus an optional telemetry ``delay`` in frames). For our scenarios
  that is the faulted line opened at clearing, when the fault is cleared by tripping it.
  Nothing about the fault itself: not its time, place or impedance, and not the clearing
  of a fault that leaves the network as it was (no topology change is reported).
- ``none``: no event at all; the estimator keeps the pre-fault network.

At every level the estimator is told the network configuration before the fault (the
``outages``): the operator's topology processor knows which lines were out of service.
"""

from __future__ import annotations

from dataclasses import dataclass

from dsebench.grid_models.dynamics import Topology
from dsebench.grid_models.errors import DsebenchError

LEVELS = ("oracle", "breakers", "none")


@dataclass(frozen=True)
class BreakerOperation:
    """A breaker operation the control centre sees: ``line`` opened at ``t`` s."""

    t: float
    line: str
    action: str = "open"


@dataclass(frozen=True)
class EventInfo:
    """The event information of one scenario at one level.

    ``level``: one of ``LEVELS``; ``outages``: the pre-fault configuration (branches out of
    service); ``breakers``: the breaker operations reported (``breakers`` level only);
    ``_segments``: (start time [s], Topology) of each interval the estimator may model,
    relative to the configuration. Only the ``oracle`` level holds a fault.
    """

    level: str
    outages: tuple = ()
    breakers: tuple = ()
    _segments: tuple = ((0.0, Topology()),)

    def segments(self) -> list[tuple[float, Topology]]:
        """(start time, topology) of each constant-topology interval the estimator is told of."""
        return list(self._segments)

    @property
    def knows_fault(self) -> bool:
        return any(topo.fault is not None for _, topo in self._segments)

    @classmethod
    def from_scenario(cls, scenario, level: str = "oracle", *, delay_frames: int = 0, dt: float = 0.02) -> "EventInfo":
        """What an estimator is told of ``scenario`` (a :class:`dsebench.grid_models.simulate.Scenario`) at ``level``.

        ``delay_frames``: the breaker telemetry arrives this many frames (of ``dt`` s) late
        (``breakers`` level only)."""
        check_level(level)
        check_delay(delay_frames)
        outages = tuple(scenario.outages)
        if level == "oracle":
            return cls(level, outages, (), tuple(scenario.segments()))
        if level == "none" or scenario.fault is None or not scenario.trip:
            return cls(level, outages)
        t_open = float(scenario.t_clear) + int(delay_frames) * float(dt)
        op = BreakerOperation(t_open, scenario.fault.branch)
        return cls(level, outages, (op,), ((0.0, Topology()), (t_open, Topology(outages=frozenset({op.line})))))


def check_level(level) -> str:
    if level not in LEVELS:
        raise DsebenchError(f"unknown events level {level!r} (allowed: {', '.join(LEVELS)})")
    return level


def check_delay(delay_frames) -> int:
    if isinstance(delay_frames, bool) or not isinstance(delay_frames, int) or delay_frames < 0:
        raise DsebenchError(f"breaker delay {delay_frames!r} must be a whole number of frames >= 0")
    return delay_frames


def as_event_info(events) -> EventInfo | None:
    """An :class:`EventInfo` from what ``init_state`` was given: EventInfo, None, or a Scenario
    (a caller outside the harness, e.g. a notebook, that means the oracle level)."""
    if events is None or isinstance(events, EventInfo):
        return events
    if hasattr(events, "segments") and hasattr(events, "outages"):
        return EventInfo.from_scenario(events, "oracle")
    raise DsebenchError(f"init_state takes an EventInfo (or None), not {type(events).__name__}")
