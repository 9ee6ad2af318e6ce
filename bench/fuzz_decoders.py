"""Coverage-guided fuzzing (atheris) of every decoder: only the typed error may escape.

    .venv/bin/python bench/fuzz_decoders.py --seconds 60            # all targets, 60 s each
    .venv/bin/python bench/fuzz_decoders.py --seconds 5 --targets vicon,dac_command

Each target runs in its own process for the given time, seeded with valid encodings, with
the protocol and robot_model modules instrumented. An input that raises anything other than
the allowed error (protocol.errors.DecodeError; protocol.config.ConfigError for the
config loaders) is counted as a failure and saved under runs/fuzz/<target>/; fuzzing goes
on. The figures (executions, rate, failures) are written to docs/fuzz.md with the command.
The targets import the project's modules inside their functions: the fuzzing child must
import them first, under atheris' instrumentation.

The same targets and seeds drive the bounded hypothesis pass in tests/bench/test_fuzz_decoders.py.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import io
import json
import os
import re
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

SECRET = b"fuzz-secret"


@dataclass(frozen=True)
class Target:
    """One decoder under test: `run(data)` may raise only `allowed`."""

    name: str
    run: Callable[[bytes], object]
    allowed: type[BaseException]
    seeds: Callable[[], list[bytes]]
    max_len: int


def _tmp_file() -> Path:
    d = Path(tempfile.gettempdir()) / f"fuzz-cfg-{os.getpid()}"
    d.mkdir(exist_ok=True)
    return d / "cfg.toml"


def _via_file(load: Callable[[Path], object]) -> Callable[[bytes], object]:
    def run(data: bytes) -> object:
        p = _tmp_file()
        p.write_bytes(data)
        return load(p)
    return run


def _control_request(data: bytes) -> object:
    from protocol import ReplayGuard, decode_request, verify_request  # atheris: instrumented first

    req = decode_request(data)
    verify_request(SECRET, req)
    return ReplayGuard(window=5.0).check(req, 1.7e9)


class NeverRaised(Exception):
    """For targets that must not raise at all (they answer every input)."""


class _StubCore:
    """What the emulator's control handler calls on its core (no physics)."""

    def fire(self, name: str, now: float) -> int:
        return len(name)

    def inject(self, fault: object, now: float) -> None:
        return None


class _StubShell:
    def __init__(self) -> None:
        self.core = _StubCore()
        self.control_requests = 0


def _emulator_control(data: bytes) -> object:
    """plant_emulator.shell.EmulatorShell.handle_control: every datagram gets a JSON reply
    {"ok": ...}; nothing may escape."""
    from plant_emulator.shell import EmulatorShell  # atheris: instrumented first

    rep = EmulatorShell.handle_control(_StubShell(), data, 1.0)  # type: ignore[arg-type]
    if not isinstance(rep, dict) or "ok" not in rep:
        raise AssertionError(f"bad reply {rep!r}")
    json.dumps(rep)
    return rep


def _emulator_control_seeds() -> list[bytes]:
    return [b'{"fire": "short_outage"}',
            b'{"inject": {"kind": "mocap_outage", "at": 0.5, "duration": 0.05}}',
            b'{"inject": {"kind": "impulse", "duration": 0.04, "force": [0.004, 0, 0], '
            b'"torque": [2e-5, 0, 0]}}',
            b'{"restart": 0.2}']


def _flight_log(data: bytes) -> object:
    """protocol.flightlog.read_flight_log on arbitrary bytes (a corrupt or truncated log)."""
    from protocol import read_flight_log  # atheris: instrumented first

    p = _tmp_file().with_suffix(".mcap")
    p.write_bytes(data)
    return read_flight_log(p)


def _flight_log_seeds() -> list[bytes]:
    from protocol import FlightLogConfig, FlightLogWriter  # atheris: instrumented first

    out = []
    with tempfile.TemporaryDirectory() as d:
        for comp in ("none", "lz4"):
            p = Path(d) / f"log_{comp}.mcap"
            w = FlightLogWriter(p, FlightLogConfig(chunk_bytes=2048, compression=comp),
                                metadata={"config": "x"}, epoch_offset=0.0, threaded=False)
            for i in range(12):
                w.log_tick(0.001 * i, {"t": 0.001 * i, "mode": "HOVER", "u": [1e-3, 0.0, i],
                                       "ok": True, "x": None})
            w.log_event(0.005, "mode", mode="HOVER")
            w.log_status(0.01, {"tick": {"count": 12}})
            w.pump()
            w.close()
            data = p.read_bytes()
            out += [data, data[: len(data) * 2 // 3]]  # finished, and cut short by a kill
    return out


def _scenario(data: bytes) -> object:
    """plant_emulator.scenario.load_scenario on a file (a copy of nominal.toml beside it)."""
    from plant_emulator import load_scenario  # atheris: instrumented first

    d = _tmp_file().parent
    base = d / "nominal.toml"  # what the seeds' `extends = "nominal"` names, beside them
    if not base.exists():
        base.write_bytes((REPO / "configs" / "scenarios" / "nominal.toml").read_bytes())
    p = d / "fuzzed.toml"
    p.write_bytes(data)
    return load_scenario(str(p), d)


def _vicon_seeds() -> list[bytes]:
    from protocol import ViconObject, ViconPacket, encode_vicon  # atheris: instrumented first

    robot = ViconObject("robot", (12.5, -300.0, 150.0), (0.1, -0.2, 3.0))
    wand = ViconObject("wand", (1.0, 2.0, 3.0), (0.0, 1.5, 0.0))
    return [encode_vicon(ViconPacket(7, (robot,)), pad_to=None),
            encode_vicon(ViconPacket(8, (robot, wand)), pad_to=256),
            encode_vicon(ViconPacket(9, ()), pad_to=None)]


def _dac_command_seeds() -> list[bytes]:
    from protocol import DacCommand, encode_dac_command  # atheris: instrumented first

    return [encode_dac_command(DacCommand(5, 1000, (1500.0, 1400.0, 0.0, 1850.0), 1, 12.5)),
            encode_dac_command(DacCommand(0, 0, (0.0, 0.0, 0.0, 0.0), 2, 0.0))]


def _dac_sync_seeds() -> list[bytes]:
    from protocol import DacSync, encode_dac_sync  # atheris: instrumented first

    return [encode_dac_sync(DacSync(1000, 3.0303, 990, 3, 7, 0, 5)),
            encode_dac_sync(DacSync(0, 0.0))]


def _request_seeds() -> list[bytes]:
    from protocol import encode_request, make_request  # atheris: instrumented first

    return [encode_request(make_request(SECRET, "fly", {"name": "saccade_x", "n": 2}, ts=1.7e9,
                                        nonce="0123456789abcdef")),
            encode_request(make_request(SECRET, "status", ts=1.7e9, nonce="ab" * 16))]


def _reply_seeds() -> list[bytes]:
    from protocol import ControlReply, encode_reply  # atheris: instrumented first

    return [encode_reply(ControlReply(True, "status", "ab" * 8, result={"mode": "HOVER"})),
            encode_reply(ControlReply(False, "fly", "cd" * 8, error="no policy"))]


def _artifact_seeds(kind: str) -> list[bytes]:
    from protocol import (  # atheris: instrumented first
        PolicyArtifact,
        ReferenceArtifact,
        save_policy,
        save_reference,
    )

    rng = np.random.default_rng(0)
    n, hid = 6, 4
    t = 0.01 * np.arange(n)
    x = rng.normal(size=(n, 13))
    x[:, 6:10] /= np.linalg.norm(x[:, 6:10], axis=1, keepdims=True)
    out = []
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "a.npz"
        if kind == "reference":
            save_reference(p, ReferenceArtifact("r", 0.01, t, x, rng.normal(size=(n, 3)),
                                                ((0.01, 0.04),)))
        else:
            r1 = rng.normal(size=(n, 3))
            r1 /= np.linalg.norm(r1, axis=1, keepdims=True)
            w = (rng.normal(size=(hid, 14)), rng.normal(size=hid), rng.normal(size=(hid, hid)),
                 rng.normal(size=hid), rng.normal(size=(3, hid)), rng.normal(size=3))
            save_policy(p, PolicyArtifact("p", hid, "tanh", w, np.zeros(14), np.ones(14),
                                          np.zeros(3), np.ones(3), 0.01, t, x,
                                          rng.normal(size=(n, 3)), rng.normal(size=(n, 12)),
                                          np.ones(12), r1))
        out.append(p.read_bytes())
    # an uncompressed copy too: its bytes are closer to the arrays the fuzzer should mutate
    with np.load(io.BytesIO(out[0])) as z:
        arrays = {k: z[k] for k in z.files}
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    out.append(buf.getvalue())
    return out


def _config_seeds(name: str) -> list[bytes]:
    return [(REPO / "configs" / name).read_bytes()]


def targets() -> dict[str, Target]:
    """Every decoder that exists, by name (imports are local so the child can instrument)."""
    from protocol import (  # atheris: instrumented first
        ConfigError,
        DecodeError,
        decode_dac_command,
        decode_dac_sync,
        decode_policy,
        decode_reference,
        decode_reply,
        decode_vicon,
    )
    from robot_model import load_actuators, load_robot_params  # atheris: instrumented first

    ts = [
        Target("vicon", decode_vicon, DecodeError, _vicon_seeds, 2048),
        Target("dac_command", decode_dac_command, DecodeError, _dac_command_seeds, 300),
        Target("dac_sync", decode_dac_sync, DecodeError, _dac_sync_seeds, 300),
        Target("control_request", _control_request, DecodeError, _request_seeds, 5000),
        Target("control_reply", decode_reply, DecodeError, _reply_seeds, 5000),
        Target("reference", decode_reference, DecodeError, lambda: _artifact_seeds("reference"),
               1 << 16),
        Target("policy", decode_policy, DecodeError, lambda: _artifact_seeds("policy"), 1 << 16),
        Target("robot_config", _via_file(load_robot_params), ConfigError,
               lambda: _config_seeds("robot.toml"), 4096),
        Target("actuators_config", _via_file(load_actuators), ConfigError,
               lambda: _config_seeds("actuators.toml"), 8192),
        Target("flight_log", _flight_log, DecodeError, _flight_log_seeds, 1 << 14),
        Target("emulator_control", _emulator_control, NeverRaised, _emulator_control_seeds,
               4096),
        Target("scenario", _scenario, ConfigError,
               lambda: [(REPO / "configs" / "scenarios" / n).read_bytes()
                        for n in ("fault_mocap_storm.toml", "nominal.toml")], 16384),
    ]
    return {t.name: t for t in ts}


# --- child: one target under atheris --------------------------------------------------------

def _child(name: str, seconds: float, stats_path: Path, crash_dir: Path) -> None:
    import atheris  # atheris: only the fuzzing child needs it

    with atheris.instrument_imports(include=["protocol", "robot_model", "plant_emulator"]):
        for mod in ("plant_emulator.scenario", "plant_emulator.faults", "protocol.artifacts",
                    "protocol.control", "protocol.dac", "protocol.vicon",
                    "protocol.flightlog", "robot_model.actuators", "protocol.config",
                    "robot_model.params"):
            importlib.import_module(mod)

    target = targets()[name]
    corpus = Path(tempfile.mkdtemp(prefix=f"fuzz-{name}-"))
    for i, s in enumerate(target.seeds()):
        (corpus / f"seed{i}").write_bytes(s)
    crash_dir.mkdir(parents=True, exist_ok=True)
    counts = {"executions": 0, "failures": 0}
    kinds: dict[str, int] = {}
    last = [time.monotonic()]

    def dump() -> None:
        stats_path.write_text(json.dumps({"target": name, **counts, "kinds": kinds}))

    def one(data: bytes) -> None:
        counts["executions"] += 1
        try:
            target.run(data)
        except target.allowed:
            pass
        except Exception as exc:  # a failure: count it, keep the input, go on
            counts["failures"] += 1
            kind = f"{type(exc).__name__} at {traceback.extract_tb(exc.__traceback__)[-1].name}"
            if kind not in kinds:
                digest = hashlib.sha1(data).hexdigest()[:12]
                (crash_dir / f"{digest}.bin").write_bytes(data)
                (crash_dir / f"{digest}.txt").write_text(traceback.format_exc())
            kinds[kind] = kinds.get(kind, 0) + 1
            dump()
        now = time.monotonic()
        if now - last[0] > 0.5:
            last[0] = now
            dump()

    dump()
    argv = [sys.argv[0], str(corpus), f"-max_total_time={max(1, round(seconds))}",
            f"-max_len={target.max_len}", "-timeout=20", "-rss_limit_mb=3072",
            "-print_final_stats=1", "-close_fd_mask=1"]
    atheris.Setup(argv, one)
    atheris.Fuzz()


# --- parent: run every target, write docs/fuzz.md --------------------------------------------

def _run_target(name: str, seconds: float, out_dir: Path) -> dict[str, object]:
    stats_path = out_dir / f"{name}.json"
    stats_path.unlink(missing_ok=True)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", name, "--seconds",
           str(seconds), "--stats", str(stats_path), "--crash-dir", str(out_dir / name)]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True,
                          timeout=seconds + 180)
    wall = time.monotonic() - t0
    stats: dict[str, object] = (json.loads(stats_path.read_text()) if stats_path.exists()
                                else {"target": name, "executions": 0, "failures": 0,
                                      "kinds": {}})
    # libFuzzer's own count is exact; the child's file lags by up to 0.5 s (failures are
    # written as they happen, so their count is exact)
    m = re.search(r"Done (\d+) runs in (\d+) second", proc.stderr)
    if m:
        stats["executions"] = int(m.group(1))
    cov = re.findall(r"cov: (\d+)", proc.stderr)
    stats["coverage"] = int(cov[-1]) if cov else None
    stats["seconds"] = seconds
    stats["wall_s"] = round(wall, 1)
    stats["exit_code"] = proc.returncode
    if proc.returncode != 0:
        stats["stderr_tail"] = proc.stderr[-2000:]
    return stats


def _write_markdown(path: Path, command: str, rows: list[dict[str, object]]) -> None:
    lines = [
        "# Decoder fuzzing",
        "",
        "Coverage-guided fuzzing with atheris (libFuzzer) of every decoder, seeded with valid",
        "encodings; protocol/ and robot_model/ are instrumented. A failure is any exception",
        "other than `protocol.errors.DecodeError` (decoders) or `protocol.config.ConfigError`",
        "(config loaders). The bounded hypothesis pass over the same targets runs in the test",
        "suite (`tests/bench/test_fuzz_decoders.py`).",
        "",
        f"Command: `{command}`",
        "",
        f"Run on {time.strftime('%Y-%m-%d %H:%M %Z')}, one process per target on a shared",
        "2-core machine (execution rates are noisy).",
        "",
        "| target | seconds | executions | exec/s | coverage | failures | failure kinds |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ex = int(r["executions"])  # type: ignore[call-overload]
        secs = float(r["seconds"])  # type: ignore[arg-type]
        kinds: dict[str, int] = r.get("kinds") or {}  # type: ignore[assignment]
        kind_txt = "; ".join(f"{k} x{v}" for k, v in kinds.items()) or "none"
        if r.get("exit_code") not in (0, None):
            kind_txt += f" (fuzzer exit code {r['exit_code']})"
        lines.append(f"| {r['target']} | {secs:g} | {ex} | {ex / secs:.0f} | "
                     f"{r.get('coverage') or ''} | {r['failures']} | {kind_txt} |")
    total_ex = sum(int(r["executions"]) for r in rows)  # type: ignore[call-overload]
    total_f = sum(int(r["failures"]) for r in rows)  # type: ignore[call-overload]
    lines += ["", f"Total: {total_ex} executions, {total_f} failures.", ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="fuzzing time per target")
    ap.add_argument("--targets", default="all", help="comma-separated names, or 'all'")
    ap.add_argument("--out", default=str(REPO / "docs" / "fuzz.md"), help="markdown report")
    ap.add_argument("--work", default=str(REPO / "runs" / "fuzz"), help="stats and crashes")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--stats", help=argparse.SUPPRESS)
    ap.add_argument("--crash-dir", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        _child(args.child, args.seconds, Path(args.stats), Path(args.crash_dir))
        return 0
    names = list(targets()) if args.targets == "all" else args.targets.split(",")
    unknown = sorted(set(names) - set(targets()))
    if unknown:
        ap.error(f"unknown target(s) {unknown}; known: {', '.join(targets())}")
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in names:
        r = _run_target(name, args.seconds, work)
        rows.append(r)
        print(f"{name:18s} {r['executions']:>10} execs  {r['failures']} failures  "
              f"cov {r.get('coverage')}", flush=True)
    command = "python bench/fuzz_decoders.py --seconds " + f"{args.seconds:g}" + (
        "" if args.targets == "all" else f" --targets {args.targets}")
    _write_markdown(Path(args.out), command, rows)
    print(f"wrote {args.out}")
    return 1 if any(int(r["failures"]) for r in rows) else 0  # type: ignore[call-overload]


if __name__ == "__main__":
    sys.exit(main())
