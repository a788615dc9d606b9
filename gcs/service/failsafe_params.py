"""Every vehicle's own setpoint-loss timeout, read from it: PX4 COM_OF_LOSS_T, ArduCopter
GUID_TIMEOUT.

The tick predicts what a vehicle does when setpoints stop (a stalled service, a vehicle
not sent to): a PX4 fails safe to HOLD after COM_OF_LOSS_T, an ArduCopter stops in
GUIDED after GUID_TIMEOUT (:meth:`gcs.service.tick.ControlTick.offboard_timeouts`,
:meth:`~gcs.service.tick.ControlTick.guided_timeouts`). Both are parameters a user sets,
so the service asks each vehicle for its own before takeover (:meth:`FailsafeTimeouts.fetch`:
PARAM_REQUEST_READ by name, chosen by the dialect of its HEARTBEAT; resent to the
vehicles that did not answer, every wait bounded) and takes any later PARAM_VALUE of the
same name too (a user changed it in flight: :meth:`FailsafeTimeouts.accept`). ArduPlane
has no such timeout (it flies its last references on): nothing is asked of it.

A value crossing the socket is checked where it enters: the name the dialect asks for,
MAV_PARAM_TYPE_REAL32 (both are floats on both autopilots), finite, and inside the
autopilot's documented range (:data:`TIMEOUT_PARAMS`). A refusal is counted by kind
(:attr:`FailsafeTimeouts.refused`), logged once per kind, and the value in use stays
(the default until a valid one came). A vehicle that never answers keeps the default,
logged once.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from gcs.service import dialect as dialects
from gcs.service.tick import GUIDED_TIMEOUT_T, OFFBOARD_LOSS_T
from protocol.dialect import Dialect
from protocol.enums import MavParamType
from protocol.messages import ParamRequestRead, ParamValue

log = logging.getLogger("gcs.service")

__all__ = ["REFUSAL_KINDS", "TIMEOUT_PARAMS", "FailsafeTimeouts", "TimeoutParam"]


@dataclass(frozen=True)
class TimeoutParam:
    """One autopilot's setpoint-loss timeout parameter: its name, its documented range
    ``[low, high]`` (s) and the value assumed until the vehicle tells its own."""

    name: str
    low: float
    high: float
    default: float

    def check(self, msg: ParamValue) -> str | None:
        """Why ``msg`` (a PARAM_VALUE of this name) is refused (a kind of
        :data:`REFUSAL_KINDS`), or None if its value is good."""
        if int(msg.param_type) != MavParamType.REAL32:
            return "type"
        v = float(msg.param_value)
        if not math.isfinite(v):
            return "not-finite"
        # the value crossed the wire as a float32: the bounds as float32 too (0.1 is
        # 0.10000000149 there, and is in GUID_TIMEOUT's range)
        if not float(np.float32(self.low)) <= v <= float(np.float32(self.high)):
            return "range"
        return None


TIMEOUT_PARAMS: dict[Dialect, TimeoutParam] = {
    # PX4 commander_params.c: COM_OF_LOSS_T, unit s, @min 0, @max 60 (default 1.0 s on
    # PX4 itself; the service keeps its 0.5 s, the simulated vehicles' default)
    Dialect.PX4: TimeoutParam("COM_OF_LOSS_T", 0.0, 60.0, OFFBOARD_LOSS_T),
    # ArduCopter Parameters.cpp: GUID_TIMEOUT, @Units s, @Range 0.1 5, default 3.0
    Dialect.ARDUCOPTER: TimeoutParam("GUID_TIMEOUT", 0.1, 5.0, GUIDED_TIMEOUT_T),
}
"""The timeout parameter of each dialect that has one (ArduPlane has none)."""

REFUSAL_KINDS = ("type", "not-finite", "range")
"""Why a PARAM_VALUE of a timeout was refused: not REAL32, NaN or infinite, outside the
autopilot's documented range."""


class FailsafeTimeouts:
    """The fleet's timeouts as its vehicles told them: :attr:`offboard_loss` (n,) s (PX4
    COM_OF_LOSS_T) and :attr:`guided_timeout` (n,) s (ArduCopter GUID_TIMEOUT), the
    defaults where a vehicle has not told (:attr:`known` False).

    ``dialect_of(i)``: vehicle i's dialect now (its last HEARTBEAT's;
    :func:`gcs.service.dialect.dialect` of its link's status). ``on_change``: called with
    this object after every accepted value (the service hands the arrays to its tick).
    ``ids``: the vehicles' ids, for the log (default: their rows). ``interval``: the
    service's setpoint interval (the mission's Δt), s: a valid timeout shorter than it
    is taken (the tick predicts the failsafe it causes) and warned of, once per vehicle
    and value, since such a vehicle fails safe between any two setpoints.
    """

    def __init__(
        self,
        n: int,
        dialect_of: Callable[[int], Dialect],
        on_change: Callable[[FailsafeTimeouts], None] | None = None,
        ids: Sequence[int] | None = None,
        interval: float | None = None,
    ) -> None:
        self.n = n
        self.interval = interval
        self.ids = list(range(n)) if ids is None else list(ids)
        self.dialect_of = dialect_of
        self.on_change = on_change
        self.offboard_loss = np.full(n, TIMEOUT_PARAMS[Dialect.PX4].default)
        self.guided_timeout = np.full(n, TIMEOUT_PARAMS[Dialect.ARDUCOPTER].default)
        self.known = np.zeros(n, dtype=bool)
        """(n,) the vehicle told a valid value of its dialect's timeout."""
        self.refused = dict.fromkeys(REFUSAL_KINDS, 0)
        """PARAM_VALUEs of a timeout refused, by kind (:data:`REFUSAL_KINDS`)."""
        self.updates = 0
        """Valid values accepted (the answers to :meth:`fetch` and any later ones)."""
        self._told: set[str] = set()
        self._answered = asyncio.Event()

    def param_of(self, i: int) -> TimeoutParam | None:
        """Vehicle i's timeout parameter (None: its autopilot has none)."""
        return TIMEOUT_PARAMS.get(self.dialect_of(i))

    def accept(self, i: int, msg: ParamValue) -> bool:
        """A PARAM_VALUE from vehicle i's autopilot: if it is its dialect's timeout and
        valid, the value in use from now on (True); refused and counted if it is that
        timeout but invalid; anything else ignored (another parameter)."""
        p = self.param_of(i)
        if p is None or msg.param_id != p.name:
            return False
        why = p.check(msg)
        if why is not None:
            self.refused[why] += 1
            if why not in self._told:
                self._told.add(why)
                log.warning(
                    "vehicle %d: refused %s = %r (%s; counted, further ones silently): "
                    "keeping %g s",
                    self.ids[i],
                    p.name,
                    msg.param_value,
                    why,
                    self._array(p)[i],
                )
            return False
        v = float(msg.param_value)
        arr = self._array(p)
        if self.known[i] and arr[i] != v:
            log.info("vehicle %d: %s now %g s (was %g s)", self.ids[i], p.name, v, arr[i])
        if self.interval is not None and v < self.interval and (not self.known[i] or arr[i] != v):
            log.warning(
                "vehicle %d: %s = %g s is shorter than the service's setpoint interval "
                "%g s: it fails safe between two setpoints (flown as it will: the tick "
                "predicts its failsafe); raise %s above %g s on the vehicle",
                self.ids[i],
                p.name,
                v,
                self.interval,
                p.name,
                self.interval,
            )
        arr[i] = v
        self.known[i] = True
        self.updates += 1
        if self.on_change is not None:
            self.on_change(self)
        if self._pending().size == 0:
            self._answered.set()
        return True

    def _array(self, p: TimeoutParam) -> np.ndarray:
        px4 = p is TIMEOUT_PARAMS[Dialect.PX4]
        return self.offboard_loss if px4 else self.guided_timeout

    def _pending(self) -> np.ndarray:
        """Rows of the vehicles with a timeout parameter that have not told it."""
        return np.array(
            [i for i in range(self.n) if not self.known[i] and self.param_of(i) is not None],
            dtype=np.intp,
        )

    async def fetch(
        self, links: Sequence, clock, timeout: float = 0.25, retries: int = 3
    ) -> np.ndarray:
        """Ask every vehicle of ``links`` (:class:`gcs.service.link.VehicleLink`, row i
        vehicle i) that has not told its timeout for it, up to ``retries + 1`` times,
        waiting at most ``timeout`` s of ``clock`` after each round (the answers arrive
        through the links' receive path: :meth:`accept`). Returns the rows that never
        answered (they keep the default; logged once)."""
        for _ in range(retries + 1):
            todo = self._pending()
            if todo.size == 0:
                break
            self._answered.clear()
            for i in todo.tolist():
                p = self.param_of(i)
                assert p is not None
                lk = links[i]
                lk.send(
                    ParamRequestRead(
                        target_system=lk.expected_sysid,
                        target_component=1,
                        param_id=p.name,
                        param_index=-1,
                    )
                )
            await _wait(self._answered, clock, timeout)
        missing = self._pending()
        if missing.size:
            names = sorted({self.param_of(i).name for i in missing.tolist()})  # type: ignore[union-attr]
            log.warning(
                "vehicles %s did not tell %s after %d requests: using the default (%s)",
                [self.ids[i] for i in missing.tolist()],
                "/".join(names),
                retries + 1,
                ", ".join(f"{p.name} {p.default:g} s" for p in TIMEOUT_PARAMS.values()),
            )
        return missing

    def as_dict(self) -> dict:
        """The values in use and the counters (for the run's record)."""
        return {
            "offboard_loss_s": self.offboard_loss.tolist(),
            "guided_timeout_s": self.guided_timeout.tolist(),
            "known": self.known.tolist(),
            "refused": dict(self.refused),
            "updates": self.updates,
        }


async def _wait(event: asyncio.Event, clock, timeout: float) -> None:
    """Until ``event`` is set or ``timeout`` s of ``clock`` passed."""
    if event.is_set():
        return
    waiter = asyncio.ensure_future(event.wait())
    timer = asyncio.ensure_future(clock.sleep(timeout))
    try:
        await asyncio.wait((waiter, timer), return_when=asyncio.FIRST_COMPLETED)
    finally:
        waiter.cancel()
        timer.cancel()


def link_dialect(fleet) -> Callable[[int], Dialect]:
    """``dialect_of`` for :class:`FailsafeTimeouts` over the links of ``fleet``
    (:class:`gcs.service.fleet_links.FleetLinks`; read at each call: they open later)."""
    return lambda i: dialects.dialect(fleet.links[i].status)
