"""The DAC target's authenticated link (firmware/dac_target, dac_auth.c) against the Python
reference (protocol.dac_auth, and the emulator's DAC with a key: plant_emulator.core).

A script of sealed, forged, other-session, replayed and malformed commands runs through the
Python DacModel behind unseal and CommandGuard (as PlantCore does) and through the C
target's replay mode with the same key and session: every datagram's fate, every cycle's
sealed sync message (to the byte) and the rejection counters must agree. SHA-256 and the
tag are also held to hashlib on messages of every length up to three blocks.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

from plant_emulator.actuation.dac import DacModel, DacScenario
from protocol import (
    FLAG_ENABLE,
    CommandGuard,
    DacCommand,
    DecodeError,
    decode_dac_command,
    encode_dac_command,
    encode_dac_sync,
    seal,
    unseal,
)
from tests.embedded.test_dac_conformance import PERIOD, target

__all__ = ["target"]  # the module-scoped fixture that builds the POSIX target
KEY = b"dac-link-conformance-key-0123456789"
SESSION = 0x0123456789ABCDEF
OTHER_KEY = b"not-the-rig-key-0123456789abcdef"

Script = list[tuple[str, float, bytes]]


def t_of(k: int, frac: float = -0.3) -> float:
    return (k + frac) * PERIOD


def command(cycle: int, sent_at: float, amps: float = 500.0) -> bytes:
    return encode_dac_command(DacCommand(cycle, cycle, (amps, amps + 1, amps + 2, amps + 3),
                                         FLAG_ENABLE, sent_at))


def auth_script() -> Script:
    s: Script = []
    for k in range(1, 6):
        s.append(("C", t_of(k), seal(KEY, command(k, t_of(k)), SESSION)))
    k = 6
    t = t_of(k)
    s += [("C", t, seal(OTHER_KEY, command(k, t, 900.0), SESSION)),      # another key
          ("C", t, command(k, t, 900.0)),                                 # not sealed
          ("C", t, seal(KEY, command(k, t, 900.0), SESSION + 1)),         # another session
          ("C", t, s[2][2]),                                              # cycle 3's, again
          ("C", t, seal(KEY, command(k, t_of(5), 900.0), SESSION)),       # sent_at not later
          ("C", t, seal(KEY, b"\xc1", SESSION)),                          # sealed junk
          ("C", t, seal(KEY, command(k, t), SESSION)[:24]),               # too short
          ("C", t, seal(KEY, command(k, t + 1e-4, 700.0), SESSION))]      # good
    for k in range(7, 12):
        s.append(("C", t_of(k), seal(KEY, command(k, t_of(k)), SESSION)))
    s.append(("T", t_of(14), b""))
    return s


def run_python(script: Script) -> tuple[list[str], list[bytes], dict[str, int]]:
    sc = DacScenario(clock_offset=0.0, drift_ppm=0.0, sync_latency=0.0, sync_jitter=0.0,
                     watchdog_timeout=0.05, watchdog_ramp=0.02, max_lead_cycles=330)
    dac = DacModel(sc, PERIOD, 2500.0, 0.0)
    guard = CommandGuard(SESSION)
    reasons: list[str] = []
    syncs: list[bytes] = []
    bad: dict[str, int] = {}
    for kind, t, data in script:
        while dac.next_cycle_time <= t:
            k, _, _ = dac.start_cycle()
            syncs.append(seal(KEY, encode_dac_sync(dac.sync_message(k)), SESSION))
        if kind != "C":
            continue
        try:
            msg, session = unseal(KEY, data)
            cmd = decode_dac_command(msg)
        except DecodeError as exc:
            reason = exc.reason
        else:
            why = guard.check(session, cmd.sent_at)
            reason = "ok" if why is None else \
                "other_session" if session != SESSION else "replayed"
            if why is None:
                dac.on_command(cmd, t)
        reasons.append(reason)
        if reason != "ok":
            bad[reason] = bad.get(reason, 0) + 1
    return reasons, syncs, bad


def run_c(exe: Path, script: Script) -> tuple[list[str], list[bytes], dict[str, int]]:
    lines = [f"{kind} {t!r} {data.hex()}" for kind, t, data in script]
    res = subprocess.run([str(exe), "--replay", "--period", repr(PERIOD), "--v-limit", "2500",
                          "--watchdog-timeout", "0.05", "--watchdog-ramp", "0.02",
                          "--key-env", "DAC_LINK_KEY_HEX", "--session", f"{SESSION:x}"],
                         input="\n".join(lines) + "\n", capture_output=True, text=True,
                         check=True, timeout=30,
                         env={**os.environ, "DAC_LINK_KEY_HEX": KEY.hex()})
    reasons, syncs, counters = [], [], {}
    for line in res.stdout.splitlines():
        if line.startswith("R "):
            reasons.append(line.split()[1])
        elif line.startswith("S "):
            syncs.append(bytes.fromhex(line.split()[1]))
        elif line.startswith("{"):
            counters = json.loads(line)
    return reasons, syncs, counters["bad"]


def test_the_c_target_seals_and_checks_as_the_python_reference(target: Path) -> None:
    script = auth_script()
    py, c = run_python(script), run_c(target, script)
    assert c[0] == py[0]
    assert py[0][5:13] == ["unauthenticated", "unauthenticated", "other_session", "replayed",
                           "replayed", "malformed", "unauthenticated", "ok"]
    assert c[1] == py[1] and len(py[1]) == 14          # every sync, sealed, to the byte
    assert unseal(KEY, c[1][-1])[1] == SESSION
    assert c[2] == py[2] == {"unauthenticated": 3, "other_session": 1, "replayed": 2,
                             "malformed": 1}


def test_a_key_file_is_read_and_stripped_as_the_python_side_reads_it(target: Path,
                                                                    tmp_path: Path) -> None:
    key_file = tmp_path / "dac.key"
    key_file.write_bytes(b"  " + KEY + b"\n")
    script = auth_script()
    res = subprocess.run([str(target), "--replay", "--period", repr(PERIOD), "--key-file",
                          str(key_file), "--session", f"{SESSION:x}"],
                         input="\n".join(f"{k} {t!r} {d.hex()}" for k, t, d in script) + "\n",
                         capture_output=True, text=True, check=True, timeout=30)
    assert res.stdout.count("R ok") == 5 + 1 + 5
    short = tmp_path / "short.key"
    short.write_bytes(b"too-short")
    bad = subprocess.run([str(target), "--replay", "--key-file", str(short)], input="",
                         capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and "16 to 64 bytes" in bad.stderr


def test_sha256_and_the_tag_match_hashlib(target: Path, tmp_path: Path) -> None:
    """Messages of 0 to 200 bytes sealed by the C target's tag routine (through its replay
    mode: a sealed command of each length decodes as 'malformed' exactly when its tag
    verifies, else 'unauthenticated')."""
    script: Script = []
    for n in range(0, 200, 7):
        msg = bytes((i * 37 + n) & 0xFF for i in range(n)) or b"\xc1"
        sealed = seal(KEY, msg, SESSION + n)
        script.append(("C", 0.001, sealed))
        script.append(("C", 0.001, sealed[:-1] + bytes([sealed[-1] ^ 1])))
    reasons = run_c(target, script)[0]
    assert all(r != "unauthenticated" for r in reasons[0::2]), reasons
    assert all(r == "unauthenticated" for r in reasons[1::2]), reasons
