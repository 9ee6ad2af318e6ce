"""Spoofing and operator lockout against the real processes on loopback.

The server's sensor sockets accept only the configured senders (here 127.0.0.1, the
emulator); a forger on 127.0.0.2 sends DAC syncs (cycle counts far back, a restart's
signature) and poses 10 cm off while the robot hovers, and nothing changes. The operator's
`land` is served while 64 source hosts flood the control port. A request captured before a
server restart is refused after it, and a kill from a PC an hour off is obeyed once.
Functional checks: each asserts the one outcome documented in docs/operations.md.
"""

from __future__ import annotations

import socket
import sys
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from protocol import (
    REPO,
    DacSync,
    ViconObject,
    ViconPacket,
    decode_reply,
    encode_dac_sync,
    encode_request,
    encode_vicon,
    make_request,
    seal,
)

sys.path.insert(0, str(REPO / "bench"))

from session import Session

from flight_server.client import NoReply, call

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

HOST_STALLS = {("server.phaselock", "lost_timeout_ms"): 200.0}
"""The tests' DAC-sync timeout, as in the other real-process tests (docs/operations.md): the
shared VM stalls a process for tens of ms now and then, and a 100 ms stall of the host with
the shipped 50 ms killed a hover here once under a load of five busy processes. These tests
judge what forged and junk datagrams do, not the host's stalls."""
ONLY_LOCAL = {("network", "mocap_sources"): ["127.0.0.1"],
              ("network", "dac_sync_sources"): ["127.0.0.1"], **HOST_STALLS}
FORGER = "127.0.0.2"


class Forger(threading.Thread):
    """Forged DAC syncs (cycle counts far back, out of order) at 330 Hz and poses 10 cm off
    at 400 Hz from FORGER to the server's two sensor ports, for `seconds`."""

    def __init__(self, mocap: tuple[str, int], sync: tuple[str, int], body: str,
                 seconds: float) -> None:
        super().__init__(daemon=True)
        self.mocap, self.sync, self.body, self.seconds = mocap, sync, body, seconds
        self.sent = 0

    def run(self) -> None:
        rng = np.random.default_rng(7)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind((FORGER, 0))
            end = time.monotonic() + self.seconds
            i = 0
            while time.monotonic() < end:
                pose = ViconPacket(10_000_000 + i, (ViconObject(
                    self.body, (100.0, 100.0, 300.0), (0.0, 0.0, 0.0)),))
                s.sendto(encode_vicon(pose), self.mocap)
                k = int(rng.integers(0, 50)) if i % 2 else 5 + i // 2
                s.sendto(encode_dac_sync(DacSync(cycle=k, dac_time=k / 330.0)), self.sync)
                self.sent += 2
                i += 1
                time.sleep(1.0 / 400.0)


def _addr(text: str) -> tuple[str, int]:
    host, port = text.rsplit(":", 1)
    return host, int(port)


def _hover(sess: Session) -> dict[str, Any]:
    sess.start_emulator("nominal")
    sess.start_server()
    sess.wait_ready(60.0)
    sess.ctl("arm")
    sess.ctl("takeoff")
    sess.wait_mode({"HOVER"}, timeout=15.0)
    time.sleep(1.0)
    return sess.status()


def _land_and_stop(sess: Session) -> dict[str, Any]:
    """The status while still hovering; then land, disarm and stop both processes."""
    after = sess.status()
    sess.ctl("land")
    sess.wait_mode({"LANDED"}, timeout=15.0)
    sess.ctl("disarm")
    assert sess.stop_server() == 0
    sess.stop_emulator()
    return after


def test_forged_syncs_and_poses_change_nothing_while_hovering(tmp_path: Path) -> None:
    sess = Session(tmp_path, overrides=ONLY_LOCAL)
    try:
        doc = tomllib.loads(sess.files.config.read_text())
        before = _hover(sess)
        body = str(doc.get("core", {}).get("body", "robot"))
        forger = Forger(_addr(doc["network"]["mocap"]), _addr(doc["network"]["dac_sync"]),
                        body, seconds=5.0)
        forger.start()
        modes = [sess.mode()]
        while forger.is_alive():
            modes.append(sess.mode())
            time.sleep(0.2)
        forger.join()
        after = _land_and_stop(sess)
    finally:
        sess.close()
    assert set(modes) == {"HOVER"}, modes
    assert after["mode"] == "HOVER"
    p0, p1 = np.array(before["estimate"]["p"]), np.array(after["estimate"]["p"])
    assert np.linalg.norm(p1 - p0) < 0.03, (p0, p1)      # the forged poses are 10 cm off
    srv = after["server"]
    assert srv["mocap_rejected_source"] >= 0.8 * forger.sent / 2
    assert srv["sync_rejected_source"] >= 0.8 * forger.sent / 2
    assert srv["sources"]["mocap"]["last_rejected"].startswith(FORGER + ":")
    assert after["counters"]["dac_restarts"] == before["counters"]["dac_restarts"]
    assert after["dac"]["restarts"] == before["dac"]["restarts"]


def test_on_an_authenticated_dac_link_syncs_forged_from_the_dacs_own_host_are_dropped(
        tmp_path: Path) -> None:
    """[dac_link] set for both processes: the emulator's DAC seals its syncs, the server its
    commands. Syncs forged from 127.0.0.1 itself (the DAC's host: the source check lets them
    through), unsigned and signed with another key, 5 s of them while hovering: the robot
    keeps hovering and every one is counted in dac_auth_rejected."""
    sess = Session(tmp_path, overrides={("dac_link", "secret"): "dac-link-loopback-0123456789",
                                        **HOST_STALLS})
    try:
        doc = tomllib.loads(sess.files.config.read_text())
        before = _hover(sess)
        sync = _addr(doc["network"]["dac_sync"])
        sent = 0
        modes = [sess.mode()]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            end = time.monotonic() + 5.0
            t_mode = 0.0
            while time.monotonic() < end:
                msg = encode_dac_sync(DacSync(cycle=5 + sent, dac_time=sent / 330.0))
                s.sendto(msg if sent % 2 else seal(b"not-the-rig-key-0123456789", msg, 1),
                         sync)
                sent += 1
                if time.monotonic() - t_mode > 0.2:
                    t_mode = time.monotonic()
                    modes.append(sess.mode())
                time.sleep(1.0 / 330.0)
        time.sleep(0.2)
        after = _land_and_stop(sess)
    finally:
        sess.close()
    assert set(modes) == {"HOVER"}, modes
    assert after["mode"] == "HOVER"
    c0, c1 = before["counters"], after["counters"]
    assert c0["dac_auth_rejected"] == 0
    assert c1["dac_auth_rejected"] == sent, (c1["dac_auth_rejected"], sent)
    assert c1["dac_restarts"] == c0["dac_restarts"] and c1["dac_replayed"] == 0
    assert after["dac"]["locked"]


def test_land_is_served_under_junk_from_64_hosts(tmp_path: Path) -> None:
    """64 sources, each its own loopback host (127.0.1.x: 64 rate-limit buckets, the general
    queue full), send bad-MAC and garbage datagrams as fast as one thread can (about
    25,000/s) while the robot hovers; `land` (flightctl's call, its usual retries) is
    answered ok and the robot lands in its usual time.

    A third of the junk names kill or land with a bad MAC, whose checks cost ~15x a bucketed
    datagram: unchecked, they outran the server's reads in the slack, the socket buffer
    stayed full and the kernel dropped the signed `land` (all three of flightctl's attempts,
    once in a whole-suite run). Each host and port's failed ones beyond its budget are now
    shed unchecked (`unverified_shed`)."""
    sess = Session(tmp_path, overrides=HOST_STALLS)  # the rig's SCHED_FIFO, the flood's target
    stop = threading.Event()
    sent = [0]

    def junk() -> None:
        socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(64)]
        for i, s in enumerate(socks):
            s.bind((f"127.0.1.{i}", 0))
        bad = [encode_request(make_request(b"not-the-secret-0123456789", c))
               for c in ("status", "land", "kill", "arm")] + [b"garbage", b"{" * 100]
        try:
            while not stop.is_set():
                for i, s in enumerate(socks):
                    try:
                        s.sendto(bad[(i + sent[0]) % len(bad)], sess.address)
                    except OSError:
                        pass
                    sent[0] += 1
                time.sleep(0.001)
        finally:
            for s in socks:
                s.close()

    try:
        _hover(sess)
        flood = threading.Thread(target=junk, daemon=True)
        flood.start()
        time.sleep(1.0)
        t0 = time.monotonic()
        rep: Any = None
        try:
            rep = call(sess.address, sess.ctl_cfg.secret, "land")   # flightctl's own retries
        except NoReply as e:
            rep = e   # judged below, with what the server counted
        t_land = time.monotonic()
        print(f"land answered after {1e3 * (t_land - t0):.1f} ms under {sent[0]} junk "
              "datagrams")
        mode = ("(no land)" if isinstance(rep, NoReply) else
                sess.wait_mode({"LANDED"}, timeout=15.0, retry_lost=True))
        landed_in = time.monotonic() - t_land
        stop.set()
        flood.join()
        st = sess.status()
        assert sess.stop_server() == 0
        sess.stop_emulator()
    finally:
        stop.set()
        sess.close()
    ctl = st["server"]["control"]
    assert not isinstance(rep, NoReply), (f"{rep}; sent {sent[0]}, control {ctl}, "
                                          f"tick {st['tick']}")
    assert rep.ok and rep.cmd == "land", rep
    assert mode == "LANDED" and landed_in < 15.0
    assert sent[0] > 10_000 and ctl["priority"] >= 1
    assert ctl["refused"].get("unauthenticated", 0) > 0
    assert ctl["unverified_shed"] > 0


def test_replay_after_a_restart_is_refused_and_an_off_clock_kill_is_obeyed_once(
        tmp_path: Path) -> None:
    sess = Session(tmp_path, overrides={("control", "replay_window_s"): 60.0},
                   rt_priority=0)
    secret = sess.ctl_cfg.secret
    status = encode_request(make_request(secret, "status"))
    kill = encode_request(make_request(secret, "kill", ts=time.time() - 3600.0))

    def ask(data: bytes) -> Any:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(1.0)
            for _ in range(10):
                s.sendto(data, sess.address)
                try:
                    return decode_reply(s.recvfrom(70000)[0])
                except (TimeoutError, ConnectionRefusedError):
                    time.sleep(0.3)
        raise AssertionError("no reply")

    try:
        sess.start_server()
        assert ask(status).ok
        r = ask(kill)
        assert r.ok and r.cmd == "kill", r
        assert sess.mode() == "KILLED"
        assert sess.stop_server() == 0
        sess.new_server_log()                  # the same config and journal, a new process
        replies = [ask(status), ask(kill)]
        assert sess.mode() == "IDLE"           # the replayed kill did nothing
        assert sess.stop_server() == 0
    finally:
        sess.close()
    for r in replies:
        assert not r.ok and "replayed" in (r.error or ""), r
