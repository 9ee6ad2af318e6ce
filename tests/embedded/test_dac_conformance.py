"""The DAC target firmware (firmware/dac_target) against the emulator's Python DAC model.

Each case is a script of datagrams arriving at DAC times and of time advancing. It is run
through plant_emulator.actuation.DacModel (decoded by protocol.decode_dac_command, rejects
counted by reason) and through the C target's POSIX build in replay mode (its core on a
virtual clock); the two must agree on every datagram's fate, every cycle's sync message,
amplitudes (to the bit) and state, and the counters at the end. The C target's amplitude
message of every cycle is read by the emulator's decoder (plant_emulator.actuation.target) and
must say what its sync and amplitudes say. One more test drives the C target over real UDP
on loopback (functional assertions only).
"""

from __future__ import annotations

import json
import shutil
import socket
import struct
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np
import pytest

from plant_emulator.actuation.dac import DacModel, DacScenario
from plant_emulator.actuation.target import decode_amplitude_report
from protocol import (
    FLAG_ENABLE,
    FLAG_KILL,
    FLAG_LAND,
    DacCommand,
    DecodeError,
    decode_dac_command,
    decode_dac_sync,
    encode_dac_command,
)

REPO = Path(__file__).resolve().parents[2]
SRC = REPO / "firmware" / "dac_target"
PERIOD = 1.0 / 330.0
V_LIMIT = 2000.0
TIMEOUT, RAMP, LEAD = 0.05, 0.1, 330  # configs/scenarios/nominal.toml


@pytest.fixture(scope="module")
def target(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if shutil.which("cc") is None:
        pytest.fail("no host C compiler (cc): the POSIX target is built with it")
    out = tmp_path_factory.mktemp("dac_target")
    subprocess.run(["make", "-s", "-C", str(SRC), f"B={out}"], check=True, timeout=60)
    return out / "dac_target"


@dataclass
class Outcome:
    """What a DAC did with a script: per datagram its reason, per cycle (sync, amplitudes,
    state); flags: per cycle those of the command applied last (the C target's only)."""

    reasons: list[str] = field(default_factory=list)
    cycles: list[tuple[tuple, tuple[float, ...], str]] = field(default_factory=list)
    flags: list[int] = field(default_factory=list)
    counters: dict[str, object] = field(default_factory=dict)


Script = list[tuple[str, float, bytes]]


def run_python(script: Script) -> Outcome:
    sc = DacScenario(clock_offset=0.0, drift_ppm=0.0, sync_latency=0.0, sync_jitter=0.0,
                     watchdog_timeout=TIMEOUT, watchdog_ramp=RAMP, max_lead_cycles=LEAD)
    dac = DacModel(sc, PERIOD, V_LIMIT, 0.0)
    out = Outcome()
    bad: dict[str, int] = {}

    def advance(t: float) -> None:
        while dac.next_cycle_time <= t:
            k, _, _ = dac.start_cycle()
            s = dac.sync_message(k)
            out.cycles.append(((s.cycle, s.dac_time, s.applied, s.late, s.missed, s.watchdog,
                                s.seq), tuple(float(a) for a in dac.amplitudes), dac.state))

    for kind, t, data in script:
        advance(t)
        if kind == "C":
            try:
                cmd = decode_dac_command(data)
            except DecodeError as exc:
                bad[exc.reason] = bad.get(exc.reason, 0) + 1
                out.reasons.append(exc.reason)
                continue
            out.reasons.append("ok")
            dac.on_command(cmd, t)
    c = dac.counters
    out.counters = {"commands": c.commands, "applied": c.applied, "late": c.late,
                    "missed": c.missed, "too_early": c.too_early, "superseded": c.superseded,
                    "ignored_killed": c.ignored_killed, "kills": c.kills, "cycles": c.cycles,
                    "watchdog": len(dac.trips), "bad": bad}
    return out


def run_c(exe: Path, script: Script) -> Outcome:
    lines = [f"{kind} {t!r} {data.hex()}" for kind, t, data in script]
    res = subprocess.run([str(exe), "--replay", "--period", repr(PERIOD), "--v-limit",
                          repr(V_LIMIT), "--watchdog-timeout", repr(TIMEOUT),
                          "--watchdog-ramp", repr(RAMP), "--max-lead", str(LEAD)],
                         input="\n".join(lines) + "\n", capture_output=True, text=True,
                         check=True, timeout=30)
    out = Outcome()
    for line in res.stdout.splitlines():
        if line.startswith("R "):
            out.reasons.append(line.split()[1])
        elif line.startswith("S "):
            f = line.split()
            s = decode_dac_sync(bytes.fromhex(f[1]))  # the Python decoder reads the C's sync
            amps = tuple(float(a) for a in f[2:6])
            a = decode_amplitude_report(bytes.fromhex(f[7]))  # and the emulator its report
            assert (a.cycle, a.dac_time, a.amplitudes) == (s.cycle, s.dac_time, amps)
            assert (a.applied, a.late, a.missed, a.watchdog) == (s.applied, s.late, s.missed,
                                                                 s.watchdog)
            out.cycles.append(((s.cycle, s.dac_time, s.applied, s.late, s.missed, s.watchdog,
                                s.seq), amps, a.state))
            out.flags.append(a.flags)
        elif line.startswith("{"):
            out.counters = json.loads(line)
    return out


def cmd(seq: int, cycle: int, amps: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0),
        flags: int = FLAG_ENABLE) -> bytes:
    a = (amps[0], amps[1], amps[2], amps[3])
    return encode_dac_command(DacCommand(seq, cycle, a, flags, 12.5))


def t_of(k: int, frac: float = -0.3) -> float:
    """A DAC time `frac` of a period after the start of cycle k (before it when negative)."""
    return (k + frac) * PERIOD


def latching_script() -> Script:
    """On time, late, missed, superseded, too early, disabled, clamped, LAND."""
    s: Script = [("C", t_of(1), cmd(0, 1))]
    s += [("C", t_of(2), cmd(1, 2, (0.0, 1.0, 2.0, 2500.0)))]      # 2500 clamps to V_LIMIT
    s += [("C", t_of(3, -0.6), cmd(2, 3)), ("C", t_of(3, -0.2), cmd(3, 3, (5.0,) * 4))]
    s += [("C", t_of(4, 0.1), cmd(4, 4))]                           # late: cycle 4 started
    s += [("C", t_of(6), cmd(5, 6, flags=FLAG_ENABLE | FLAG_LAND))]  # cycle 5 missed
    s += [("C", t_of(7), cmd(6, 7 + LEAD + 1))]                     # too early
    s += [("C", t_of(7), cmd(7, 7 + LEAD))]                         # just within the lead
    s += [("C", t_of(8), cmd(8, 8, flags=0))]                       # not enabled: zeros
    s += [("C", t_of(k), cmd(9 + k, k, (float(k),) * 4)) for k in range(9, 20)]
    s += [("T", t_of(22), b"")]
    return s


def watchdog_script() -> Script:
    """Commands stop: hold, trip after the timeout, ramp to zero; a command recovers."""
    s: Script = [("C", t_of(k), cmd(k, k, (1000.0, 800.0, 600.0, 400.0))) for k in range(1, 6)]
    s += [("T", 0.3, b"")]                                          # ~100 cycles: trip, ramp
    k = int(0.3 / PERIOD) + 2
    s += [("C", t_of(k), cmd(50, k, (300.0,) * 4)), ("C", t_of(k + 1), cmd(51, k + 1))]
    s += [("T", t_of(k + 70), b"")]                                 # a second trip, ramped out
    return s


def kill_script() -> Script:
    """Kill zeroes at once and latches; ENABLE and KILL are ignored; a disarm clears it."""
    s: Script = [("C", t_of(k), cmd(k, k)) for k in range(1, 4)]
    s += [("C", t_of(4, -0.5), cmd(4, 5, flags=FLAG_KILL))]
    s += [("C", t_of(5), cmd(5, 5)), ("C", t_of(6), cmd(6, 6, flags=FLAG_KILL))]
    s += [("C", t_of(7), cmd(7, 7, flags=0))]                       # disarm: latch cleared
    s += [("C", t_of(k), cmd(k, k)) for k in range(8, 12)]
    s += [("T", t_of(13), b"")]
    return s


def _pack(obj: object) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


GOOD = ["C", 1, 7, 3, [1.0, 2.0, 3.0, 4.0], 1, 0.5]


def _with(i: int, v: object) -> list:
    g = list(GOOD)
    g[i] = v
    return g


def bad_datagrams() -> list[bytes]:
    """Datagrams every decoder must reject (or, for some, accept) the same way."""
    good = _pack(GOOD)
    return [
        b"", b"\xc1", good[:-1], good + b"\x00", b"\x00" * 300, _pack({"a": 1}), _pack(5),
        _pack(["C"]), _pack(["S", 1, 0, 0.0, 0, 0, 0, 0, -1]), _pack(["C", 2, *GOOD[2:]]),
        _pack(["C", 1.0, *GOOD[2:]]), _pack(["C", True, *GOOD[2:]]), _pack(GOOD[:6]),
        _pack([*GOOD, 0]), _pack(_with(4, [1.0, 2.0, 3.0])), _pack(_with(4, 5.0)),
        _pack(_with(4, [1.0, 2.0, True, 4.0])), _pack(_with(4, [1.0, -1.0, 3.0, 4.0])),
        _pack(_with(4, [1.0, 2.0, 3.0, 2500.5])), _pack(_with(4, [1.0, float("nan"), 3.0, 4.0])),
        _pack(_with(4, [1.0, 2.0, float("inf"), 4.0])), _pack(_with(4, [1, 2, 3, 4])),
        _pack(_with(4, [None, 2.0, 3.0, 4.0])), _pack(_with(4, ["x", 2.0, 3.0, 4.0])),
        _pack(_with(5, 8)), _pack(_with(5, -1)), _pack(_with(5, 2**32)), _pack(_with(5, 1.0)),
        _pack(_with(5, FLAG_ENABLE | FLAG_LAND)), _pack(_with(2, -1)), _pack(_with(2, 2**32)),
        _pack(_with(2, "7")), _pack(_with(3, -5)), _pack(_with(3, 2**63)),
        _pack(_with(3, 2**63 - 1)), _pack(_with(3, 3.0)), _pack(_with(6, float("nan"))),
        _pack(_with(6, "now")), _pack(_with(6, 7)), _pack(_with(6, -1e300)),
        _pack(_with(0, "CC")), _pack(_with(0, "toolongstring")), _pack(_with(0, 67)),
        _pack(_with(6, [1.0] * 17)), b"\x97\xa1C\x01\x07\x03\x94\xca\x3f\x80\x00\x00" * 1,
        b"\x97\xa1\xff" + good[3:], _pack(_with(0, "\u00e9")),
        struct.pack(">B", 0x97) + b"\xa1C\x01\x07\x03\x94" + b"\xca\x3f\x80\x00\x00" * 4
        + b"\x01\xcb" + struct.pack(">d", 0.25),
    ]


def fuzz_script(rng: np.random.Generator) -> Script:
    """Random commands (some corrupted by a flipped or cut byte) at random arrival times."""
    s: Script = []
    t, seq = 0.0, 0
    for _ in range(600):
        t += float(rng.exponential(PERIOD * 0.7))
        k = int(t / PERIOD) + int(rng.integers(-1, 4))
        flags = int(rng.choice([FLAG_ENABLE, FLAG_ENABLE, FLAG_ENABLE, 0, FLAG_KILL,
                                FLAG_ENABLE | FLAG_LAND]))
        data = cmd(seq, max(k, 0), tuple(float(v) for v in rng.uniform(0, 2600, 4)), flags)
        seq += 1
        roll = rng.random()
        if roll < 0.1:
            b = bytearray(data)
            b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
            data = bytes(b)
        elif roll < 0.15:
            data = data[:int(rng.integers(len(data)))]
        s.append(("C", t, data))
        if rng.random() < 0.02:
            t += 0.08  # a pause past the watchdog
    s.append(("T", t + 0.2, b""))
    return s


def _agree(exe: Path, script: Script) -> Outcome:
    py, c = run_python(script), run_c(exe, script)
    assert c.reasons == py.reasons
    assert len(c.cycles) == len(py.cycles) > 0
    for i, (a, b) in enumerate(zip(c.cycles, py.cycles, strict=True)):
        assert a == b, f"cycle {i}: C {a} != Python {b}"
    assert c.counters == py.counters
    py.flags = c.flags
    return py


def test_latching(target: Path) -> None:
    py = _agree(target, latching_script())
    c = py.counters
    assert c["late"] == 1 and c["too_early"] == 1 and c["superseded"] == 1
    assert c["missed"] >= 1 and c["applied"] >= 14
    by_cycle = {sync[0]: amps for sync, amps, _ in py.cycles}
    assert by_cycle[2] == (0.0, 1.0, 2.0, V_LIMIT)  # clamped
    assert by_cycle[3] == (5.0,) * 4                # the newest command for the cycle
    assert by_cycle[8] == (0.0,) * 4                # not enabled
    flags = {sync[0]: f for (sync, _, _), f in zip(py.cycles, py.flags, strict=True)}
    assert flags[0] == 0 and flags[1] == FLAG_ENABLE     # none applied yet, then enabled
    assert flags[5] == FLAG_ENABLE                       # missed: the last applied one's
    assert flags[6] == FLAG_ENABLE | FLAG_LAND and flags[8] == 0


def test_watchdog_trip_ramp_and_recovery(target: Path) -> None:
    py = _agree(target, watchdog_script())
    assert py.counters["watchdog"] == 2
    assert [st for _, _, st in py.cycles].count("tripped") > 50
    amps = [a[0] for _, a, _ in py.cycles]
    assert max(amps) == 1000.0 and amps[-1] == 0.0
    assert any(0.0 < a < 1000.0 for a in amps)  # the ramp passes in between


def test_kill_latch(target: Path) -> None:
    py = _agree(target, kill_script())
    assert py.counters["kills"] == 1 and py.counters["ignored_killed"] == 2
    assert py.cycles[-1][1] == (100.0, 200.0, 300.0, 400.0)  # driving again after the disarm
    assert "killed" in {st for _, _, st in py.cycles} and py.cycles[-1][2] == "active"


def test_rejected_datagrams(target: Path) -> None:
    data = bad_datagrams()
    script: Script = [("C", t_of(1) + 1e-6 * i, d) for i, d in enumerate(data)]
    script.append(("T", t_of(3), b""))
    py = _agree(target, script)
    assert py.reasons.count("ok") < 8 < len(py.reasons)
    assert {"oversized", "short", "malformed", "wrong_type", "wrong_version", "bad_field",
            "out_of_range", "non_finite"} <= set(py.reasons)


def test_random_traffic(target: Path, rng: np.random.Generator) -> None:
    py = _agree(target, fuzz_script(rng))
    c = py.counters
    assert c["applied"] > 50 and c["late"] > 0 and c["kills"] > 0
    assert isinstance(c["bad"], dict) and c["bad"]


def test_udp_on_loopback(target: Path) -> None:
    """Over real sockets: commands sent ahead are applied, syncs and amplitude reports carry
    them, the DAC clock is CLOCK_MONOTONIC less --epoch, and when the commands stop the
    watchdog trips."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    amp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    amp.bind(("127.0.0.1", 0))
    amp.settimeout(2.0)
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    epoch = time.monotonic() - 100.0
    proc = subprocess.Popen([str(target), "--listen", f"127.0.0.1:{port}",
                             "--sync", f"127.0.0.1:{rx.getsockname()[1]}",
                             "--amplitudes", f"127.0.0.1:{amp.getsockname()[1]}",
                             "--cycles", "200", "--epoch", repr(epoch)],
                            stdout=subprocess.PIPE, text=True)
    try:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        first = decode_dac_sync(rx.recv(256))
        arrived = time.monotonic()
        for i in range(10):  # cycles 5 to 14 after the first sync seen, sent at once (the
            k = first.cycle + 5 + i  # watchdog trips 50 ms after their arrival)
            tx.sendto(cmd(i, k, (100.0 + i, 0.0, 0.0, 0.0)), ("127.0.0.1", port))
        syncs = [decode_dac_sync(rx.recv(256)) for _ in range(150)]
        reports = [decode_amplitude_report(amp.recv(256)) for _ in range(200)]
        out, _ = proc.communicate(timeout=10)
    finally:
        proc.kill()
    counters = json.loads(out.strip().splitlines()[-1])
    assert counters["applied"] == 10 and counters["bad"] == {}
    assert counters["watchdog"] == 1  # the commands stopped
    assert counters["state"] == "tripped" and counters["port"]["send_errors"] == 0
    assert counters["port"]["syncs_sent"] == counters["port"]["amplitudes_sent"] == 200
    if sys.platform.startswith("linux"):  # kernel receive times (SO_TIMESTAMPNS)
        assert counters["port"]["kernel_stamped"] == 10
    assert 0.0 <= arrived - (epoch + first.dac_time) < 0.5  # sent at its cycle's start
    assert first.dac_time > 100.0 and first.cycle == round(first.dac_time / PERIOD)
    applied = [s for s in syncs if s.seq >= 0]
    assert [s.seq for s in applied][:10] == list(range(10))
    assert applied[0].cycle == first.cycle + 5
    assert [s.cycle for s in syncs] == list(range(syncs[0].cycle, syncs[0].cycle + 150))
    assert [r.cycle for r in reports] == list(range(first.cycle, first.cycle + 200))
    by_cycle = {r.cycle: r for r in reports}
    for i in range(10):
        r = by_cycle[first.cycle + 5 + i]
        assert r.amplitudes == (100.0 + i, 0.0, 0.0, 0.0) and r.state == "active"
        assert r.flags == FLAG_ENABLE and r.applied == i + 1
    assert reports[-1].state == "tripped" and reports[-1].watchdog == 1
    assert reports[-1].amplitudes == (0.0,) * 4  # ramped to zero (0.02 s by default)
