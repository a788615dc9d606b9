"""The cyclic garbage collector in flight: its passes between control ticks, not in one.

CPython runs a collection pass whenever container allocations outpace deallocations by
a threshold (700 for the youngest generation), inside whatever code makes the allocation
that crosses it: in a flight, a control tick as often as the receive path. A young pass
costs a fraction of a millisecond, an older one more; a full pass traverses every tracked
object, ~136,000 once a 1000-vehicle service has started (numba's dispatchers, the
mission, the links), which took 85–92 ms of CPU here: four control ticks.

:class:`FlightGc`, from the fleet's readiness (after the kernel warm-up) to the end of
the flight:

* collects once and freezes what is alive then (``gc.freeze``): no later pass traverses
  the service's start-up state;
* turns automatic collection off, and the control loop runs the passes CPython would
  have run, by the same thresholds, once a tick's setpoints are out and before it sleeps
  (:meth:`FlightGc.between_ticks`). What the flight allocates is collected as before,
  only at an instant no tick is waiting for.

:meth:`FlightGc.stop` leaves the collector as it found it: enabled again, and the frozen
objects back in the oldest generation (if nothing was frozen before). A process that had
turned the collector off (or its threshold to 0) keeps it so: the policy then does nothing.
"""

from __future__ import annotations

import gc

__all__ = ["FlightGc"]


class FlightGc:
    """The collector's policy for one flight (:func:`gc` state is process-wide: one
    policy at a time; a second :meth:`start` while one is active does nothing)."""

    _active: FlightGc | None = None

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        """False: :meth:`start` does nothing (``ServiceOptions.gc_between_ticks``)."""
        self.active = False
        """Between :meth:`start` and :meth:`stop`, when the policy took the collector."""
        self._froze = False
        self._thresholds = (0, 0, 0)
        self.passes = [0, 0, 0]
        """Passes :meth:`between_ticks` ran, by generation."""

    def start(self) -> None:
        """Collect, freeze what is alive, and turn automatic collection off."""
        if not self.enabled or self.active or FlightGc._active is not None:
            return
        thresholds = gc.get_threshold()
        if not gc.isenabled() or thresholds[0] == 0:
            return  # the process runs without the collector: leave it so
        self._thresholds = thresholds
        gc.collect()
        # nothing frozen before: the flight's freeze is undone by stop() (gc.unfreeze
        # cannot undo one freeze of several, so another's stays as it was)
        self._froze = gc.get_freeze_count() == 0
        if self._froze:
            gc.freeze()
        gc.disable()
        self.active = True
        FlightGc._active = self

    def between_ticks(self) -> int:
        """The pass CPython's allocator would have run by now, if any: the oldest
        generation whose count is over its threshold once the youngest's is (the full
        pass's extra condition, a quarter of the long-lived objects pending, is not
        visible from Python; with the start-up state frozen a full pass is a small one).
        Returns the generation collected, or -1."""
        if not self.active:
            return -1
        count = gc.get_count()
        t = self._thresholds
        if count[0] <= t[0]:
            return -1
        gen = 2 if count[2] > t[2] and t[2] else 1 if count[1] > t[1] and t[1] else 0
        gc.collect(gen)
        self.passes[gen] += 1
        return gen

    def stop(self) -> None:
        """Automatic collection on again, and the flight's freeze undone."""
        if not self.active:
            return
        self.active = False
        FlightGc._active = None
        if self._froze:
            gc.unfreeze()
        gc.enable()
