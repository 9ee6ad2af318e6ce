"""The flight core's watchdogs: DAC sync, DAC restart, DAC link, mocap age, crash,
geofence and operator.

They run once a tick, after the estimator and before the controller, and raise mode events
through the core. The order of the checks is fixed: a lost DAC sync, a restarted DAC, the
DAC's own counters (its watchdog tripped, too few cycles applied), the mocap age (kill,
lost, blind descent), a robot tipped over on the floor, the geofence, the operator's
heartbeat (no request for cfg.operator_timeout: land). Times are in s on the host's
monotonic clock.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

from flight_server.core.config import CoreConfig
from flight_server.core.modes import FLYING, Event, Mode, ModeMachine
from flight_server.estimator import Estimate
from flight_server.sync import MocapIngest, PhaseLock

RaiseEvent = Callable[[Event, Estimate, float, str], bool]
"""Raise a mode event: (event, estimate, now in s, reason) -> whether the machine accepted it."""


class Watchdogs:
    """The watchdogs of one flight core and the state they keep between ticks.

    mocap, phase, modes and counters are the core's own objects. The counters dict gets
    "dac_restarts", "dac_watchdog", "dac_link", "mocap_lost", "geofence" and "operator_lost"
    counted here. `operator(now)` is told of every operator request that counts as a
    heartbeat.
    cfg.crash_tilt_deg is read once, at construction. Every other setting is read from the
    `cfg` passed to each call.
    """

    def __init__(self, cfg: CoreConfig, mocap: MocapIngest, phase: PhaseLock,
                 modes: ModeMachine, counters: dict[str, int], raise_event: RaiseEvent) -> None:
        self.mocap = mocap
        self.phase = phase
        self.modes = modes
        self.counters = counters
        self._raise = raise_event
        self._cos_crash = math.cos(math.radians(cfg.crash_tilt_deg))
        self._restarts_seen = phase.restarts
        self._mocap_lost_at: float | None = None
        self._crash_since: float | None = None
        self._outside_fence = False
        # the DAC's counters at each sync seen while flying: (now, applied, missed, watchdog)
        self._dac_seen: deque[tuple[float, int, int, int]] = deque()
        self._dac_syncs = -1
        self._dac_link_raised = False
        self._operator_at: float | None = None  # the last operator request (s)
        self._operator_raised = False

    def operator(self, now: float) -> None:
        """An operator request at `now` (s): the operator watchdog's heartbeat."""
        self._operator_at = now

    def operator_age(self, now: float) -> float | None:
        """s since the last operator request (None: none yet)."""
        return None if self._operator_at is None else now - self._operator_at

    def _operator(self, cfg: CoreConfig, est: Estimate, now: float) -> None:
        """No operator request for cfg.operator_timeout in TAKEOFF, HOVER or TRACKING:
        land (once per flight; Crazyflie's commander watchdog is the model). A flight is
        started by a request, so the clock runs from it."""
        if cfg.operator_timeout <= 0.0 or self._operator_raised or \
                self.modes.mode not in (Mode.TAKEOFF, Mode.HOVER, Mode.TRACKING):
            return
        age = self.operator_age(now)
        if age is not None and age > cfg.operator_timeout:
            self._operator_raised = True
            self.counters["operator_lost"] += 1
            self._raise(Event.LAND, est, now, f"no operator heartbeat for {age:.2f} s "
                        f"(timeout {cfg.operator_timeout:g} s): landing")

    def _dac_link(self, cfg: CoreConfig, est: Estimate, now: float, mode: Mode) -> bool:
        """The DAC's own counters, read at each new sync while flying: its watchdog tripped
        (amplitudes ramped to zero: no command reached it in time), or it applied fewer than
        cfg.dac_link_min_applied of its cycles over the last cfg.dac_link_window. Either
        aborts to the fallback (once per flight for the link; TAKEOFF, HOVER, TRACKING).
        True when an event was raised."""
        ph = self.phase
        if ph.syncs == self._dac_syncs:
            return False
        self._dac_syncs = ph.syncs
        c = ph.dac_counters()
        seen = self._dac_seen
        snap = (now, c["applied"], c["missed"], c["watchdog"])
        prev = seen[-1] if seen else None
        seen.append(snap)
        while len(seen) > 2 and seen[1][0] <= now - cfg.dac_link_window:
            seen.popleft()
        active = mode in (Mode.TAKEOFF, Mode.HOVER, Mode.TRACKING)
        if prev is not None and snap[3] > prev[3]:
            self.counters["dac_watchdog"] += 1
            if active:
                return self._raise(Event.ABORT, est, now, "DAC watchdog tripped (no command "
                                   "in time; amplitudes ramped down): fallback")
        base = seen[0]
        if self._dac_link_raised or not active or now - base[0] < cfg.dac_link_window:
            return False
        applied, missed = snap[1] - base[1], snap[2] - base[2]
        if applied + missed > 0 and applied < cfg.dac_link_min_applied * (applied + missed):
            self._dac_link_raised = True
            self.counters["dac_link"] += 1
            return self._raise(Event.ABORT, est, now, f"DAC applied {applied} of "
                               f"{applied + missed} cycles in the last "
                               f"{1000 * (now - base[0]):.0f} ms: fallback")
        return False

    def check(self, cfg: CoreConfig, est: Estimate, now: float) -> None:
        """Run every watchdog at `now` on the tick's estimate, raising the events due."""
        mode = self.modes.mode
        if self.phase.lost(now) and mode not in (Mode.IDLE, Mode.KILLED):
            self._raise(Event.DAC_LOST, est, now, "DAC sync lost")
            return
        restarts = self.phase.restarts
        if restarts < self._restarts_seen:  # the phase lock's counters were reset
            self._restarts_seen = restarts
        if restarts > self._restarts_seen:
            # the DAC restarted (the phase lock confirmed a cycle count that went back): no
            # command reached it while the lock was rebuilt and its state is unknown, so a
            # flight does not go on with the maneuver; the fallback lands
            # (docs/operations.md). A relock for sync jitter alone (a stalled host) and a lone
            # stray sync far behind (unconfirmed, flight_server.sync.phaselock) do not abort.
            self._restarts_seen = restarts
            self.counters["dac_restarts"] += 1
            if mode in FLYING and mode is not Mode.RECOVERY:
                self._raise(Event.ABORT, est, now, "DAC restarted (cycle count back): fallback")
                mode = self.modes.mode
        if mode not in FLYING:
            self._mocap_lost_at = None
            self._outside_fence = False
            self._dac_seen.clear()
            self._dac_link_raised = False
            self._operator_raised = False
            return
        if self._dac_link(cfg, est, now, mode):
            return
        age = self.mocap.age_s(now)
        if age > cfg.mocap_kill_after:
            self._raise(Event.KILL, est, now, f"no mocap for {age:.2f} s")
            return
        if age > cfg.mocap_timeout:
            if self._mocap_lost_at is None:
                self._mocap_lost_at = now
                self.counters["mocap_lost"] += 1
                self._raise(Event.MOCAP_LOST, est, now, f"no mocap for {1000 * age:.0f} ms")
            elif self.modes.mode is Mode.RECOVERY and self.blind(cfg, now, est):
                why = "blind descent" if age > cfg.mocap_land_after else \
                    "estimate lost, blind descent"
                self._raise(Event.MOCAP_BLIND, est, now,
                            f"no mocap for {1000 * age:.0f} ms: {why}")
            return
        self._mocap_lost_at = None
        if self._crashed(cfg, now):
            self._raise(Event.CRASH, est, now, "robot tipped over on the floor")
            return
        if est.healthy:
            self._geofence(cfg, est, now, mode)
        self._operator(cfg, est, now)

    def blind(self, cfg: CoreConfig, now: float, est: Estimate) -> bool:
        """Fly without an estimate at `now`: mocap lost and silent past mocap_land_after, or
        lost and the filter has given up coasting (`est` unhealthy: past its max_coast_s,
        shorter than mocap_land_after, its estimate is zeros, which a controller would chase
        with nearly twice the weight and no attitude control)."""
        return self._mocap_lost_at is not None and (
            not est.healthy or self.mocap.age_s(now) > cfg.mocap_land_after)

    def _crashed(self, cfg: CoreConfig, now: float) -> bool:
        """Low and tilted beyond crash_tilt for crash_hold: lying on its side or back.

        Judged on the newest mocap pose (fresh: the mocap watchdog runs first), not on the
        estimate: the filter's model has no ground torques, so a robot lying on its side
        while driven is the one case where its attitude is wrong (seen: the estimate's tilt
        jumping between 6 and 168 deg for a robot at 61 deg)."""
        s = self.mocap.last_sample
        if s is None:
            return False
        q = s.q
        r33 = 1.0 - 2.0 * (float(q[1]) ** 2 + float(q[2]) ** 2)
        if float(s.p[2]) < cfg.crash_height and r33 < self._cos_crash:
            if self._crash_since is None:
                self._crash_since = now
            return now - self._crash_since >= cfg.crash_hold
        self._crash_since = None
        return False

    def _geofence(self, cfg: CoreConfig, est: Estimate, now: float, mode: Mode) -> None:
        """Leaving the geofence box (m, world) raises GEOFENCE, once per excursion.

        In RECOVERY a sideways exit kills instead.
        """
        p = est.p
        lo, hi = cfg.geofence_min, cfg.geofence_max
        inside = lo[0] <= p[0] <= hi[0] and lo[1] <= p[1] <= hi[1] and lo[2] <= p[2] <= hi[2]
        # raised once per excursion: the fallback's landing must not be re-aborted on
        # every tick while it brings the robot back inside
        if not inside and not self._outside_fence:
            self._outside_fence = True
            sideways = not (lo[0] <= p[0] <= hi[0] and lo[1] <= p[1] <= hi[1]
                            and p[2] <= hi[2])
            if mode is Mode.RECOVERY and sideways:
                # the fallback has no position control: it cannot bring the robot back
                # (below the floor bound is only the estimate; the floor holds the robot)
                self.counters["geofence"] += 1
                self._raise(Event.KILL, est, now,
                            f"left the geofence at {p.round(3)} while recovering")
            elif self._raise(Event.GEOFENCE, est, now, f"left the geofence at {p.round(3)}"):
                self.counters["geofence"] += 1
        elif inside:
            self._outside_fence = False
