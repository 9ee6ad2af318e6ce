"""What the console knows of the flight: the last status and the flown path.

`Telemetry` polls the server's `status` through a `FlightClient` from a thread of its own
(`poll` s apart) and keeps the estimate positions of the current flight: a flight starts
when the mode leaves the ground (IDLE, ARMED, LANDED, KILLED) and its path is kept until the
next one starts. While a page is open (`viewer`) and the server runs an operator watchdog
(`status` -> operator.timeout_s > 0), the poll also sends a `heartbeat` every quarter of
its timeout: an open console is an operator present, a closed tab or a lost network lands
the robot. `ReferenceLibrary` reads the desired path of a trajectory from the
config's [paths].references folder (protocol.load_reference), downsampled for the page.
"""

from __future__ import annotations

import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flight_server.client import FlightClient, NoReply, base_mode
from protocol import ConfigError, DecodeError, Section, load_reference, load_toml

GROUND = frozenset({"IDLE", "ARMED", "LANDED", "KILLED"})
"""Modes on the ground: leaving them starts a new flown path."""
MAX_PATH = 6000  # positions kept per flight (10 min at 10 Hz); older ones are dropped
REFERENCE_POINTS = 400  # positions of a desired path sent to the page at most
NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")
"""A trajectory name the console asks for (a file name in the references folder)."""


@dataclass(frozen=True)
class Snapshot:
    """The console's view at one poll.

    status: the last status reply (None before the first). error: why the last poll failed
    (None when it did not). flight: the flight counter. path_end: index one past the last
    position of the flown path (positions are numbered from the flight's start).
    """

    status: dict[str, Any] | None
    error: str | None
    flight: int
    path_end: int
    polled_at: float


class Telemetry:
    """Polls `client.status()` every `poll` s from a thread; thread-safe readers."""

    def __init__(self, client: FlightClient, poll: float = 0.1,
                 max_path: int = MAX_PATH) -> None:
        self.client = client
        self.poll = poll
        self.max_path = max_path
        self._lock = threading.Lock()
        self._status: dict[str, Any] | None = None
        self._error: str | None = None
        self._polled_at = 0.0
        self._flight = 0
        self._path: list[list[float]] = []
        self._path_base = 0  # index of _path[0] in the flight's numbering
        self._last_mode = ""
        self._viewers = 0
        self._beat_at = -1e9
        self.heartbeats = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- updates -----------------------------------------------------------------------------
    def update(self, status: dict[str, Any] | None, error: str | None = None) -> None:
        """Take one poll's result: a status reply, or None and the reason it failed."""
        with self._lock:
            self._polled_at = time.time()
            self._error = error
            if status is None:
                return
            self._status = status
            mode = base_mode(str(status.get("mode", "")))
            if mode not in GROUND and (self._last_mode in GROUND or not self._last_mode):
                self._flight += 1
                self._path = []
                self._path_base = 0
            self._last_mode = mode
            p = (status.get("estimate") or {}).get("p")
            if mode not in GROUND and isinstance(p, list) and len(p) == 3 \
                    and all(isinstance(v, int | float) for v in p):
                self._path.append([round(float(v), 4) for v in p])
                if len(self._path) > self.max_path:
                    drop = len(self._path) - self.max_path
                    del self._path[:drop]
                    self._path_base += drop

    def viewer(self, delta: int) -> None:
        """A page opened (+1) or went away (-1)."""
        with self._lock:
            self._viewers = max(0, self._viewers + delta)

    def _heartbeat_due(self, now: float) -> bool:
        with self._lock:
            op = (self._status or {}).get("operator") or {}
            timeout = float(op.get("timeout_s") or 0.0)
            return self._viewers > 0 and timeout > 0.0 and now - self._beat_at >= timeout / 4

    def poll_once(self) -> None:
        try:
            now = time.monotonic()
            if self._heartbeat_due(now):
                self._beat_at = now
                self.client.heartbeat()
                self.heartbeats += 1
            self.update(self.client.status())
        except NoReply as exc:
            self.update(None, str(exc))
        except Exception as exc:  # a refusal or a reply it cannot read: shown, not fatal
            self.update(None, f"{type(exc).__name__}: {exc}")

    # -- readers -----------------------------------------------------------------------------
    def snapshot(self) -> Snapshot:
        with self._lock:
            return Snapshot(self._status, self._error, self._flight,
                            self._path_base + len(self._path), self._polled_at)

    def path_since(self, flight: int, start: int) -> tuple[int, int, list[list[float]]]:
        """(flight, first index, positions (m) from index `start` of `flight` on); the whole
        kept path of the current flight when `flight` is not the current one."""
        with self._lock:
            if flight != self._flight:
                start = self._path_base
            i = max(start, self._path_base) - self._path_base
            return self._flight, self._path_base + i, [list(p) for p in self._path[i:]]

    # -- thread ------------------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="console-poll", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            t0 = time.monotonic()
            self.poll_once()
            self._stop.wait(max(0.0, self.poll - (time.monotonic() - t0)))

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None


def references_dir(config_path: str | Path) -> Path | None:
    """The config's [paths].references folder (relative to the config file), or None."""
    path = Path(config_path)
    try:
        doc = load_toml(path)
    except ConfigError:
        return None
    paths = Section(doc, path.name).sub("paths", default_empty=True).table
    raw = paths.get("references")
    if not isinstance(raw, str) or not raw:
        return None
    d = Path(raw)
    return d if d.is_absolute() else (path.parent / d).resolve()


class ReferenceLibrary:
    """Desired paths by trajectory name: positions (m, shape (N, 3)) from `folder`/NAME.npz,
    at most `points` of them; each file read once (a missing one is looked for again)."""

    def __init__(self, folder: Path | None, points: int = REFERENCE_POINTS) -> None:
        self.folder = folder
        self.points = points
        self._cache: dict[str, dict[str, Any]] = {}
        self._lock = threading.Lock()

    def get(self, name: str) -> dict[str, Any] | None:
        """{"name", "duration_s", "t" (s, (N,)), "p" (m, (N, 3))} or None (no such file)."""
        if not NAME.fullmatch(name) or self.folder is None:
            return None
        with self._lock:
            if name in self._cache:
                return self._cache[name]
        out = self._load(name)
        if out is not None:
            with self._lock:
                self._cache[name] = out
        return out

    def _load(self, name: str) -> dict[str, Any] | None:
        assert self.folder is not None
        f = self.folder / f"{name}.npz"
        try:
            art = load_reference(f)
        except (OSError, DecodeError, ValueError, KeyError):
            return None
        p = np.asarray(art.x)[:, 0:3]
        t = np.asarray(art.t)
        step = max(1, int(np.ceil(len(p) / self.points)))
        idx = np.r_[np.arange(0, len(p), step), len(p) - 1] if len(p) else np.arange(0)
        idx = np.unique(idx)
        return {"name": name, "duration_s": round(float(t[-1] - t[0]), 3) if len(t) else 0.0,
                "t": np.round(t[idx], 4).tolist(), "p": np.round(p[idx], 4).tolist()}


__all__ = ["GROUND", "NAME", "ReferenceLibrary", "Snapshot", "Telemetry", "references_dir"]
