"""flightctl: the operator CLI over the control port.

    flightctl --config configs/emulator.toml status|list|arm|disarm|takeoff|hover|
              fly NAME [NAME ...]|queue|land|abort|kill|reset|watch  [--json]

The control address and shared secret come from the same config file as the server's.
A readable table by default, `--json` for scripts (one JSON object; `watch --json`: one per
line). A request unanswered within `--timeout` is re-sent with a fresh nonce and timestamp
(up to `--retries` times); a late reply to an earlier attempt is accepted too. Only a
reply signed with the secret and carrying the nonce of one of the attempts is believed
(a forged "ok" is ignored and counted). A "busy" or "rate limited" reply (the request was
not handled) is retried with a fresh nonce after a short back-off for up to `--busy-for`
seconds. The request path is `flight_server.client.api.call`, shared with `FlightClient`.
Exit codes: 0 ok, 1 the server answered with an error, 2 usage or configuration error,
3 no reply.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from typing import Any, TextIO

from flight_server.client.api import BUSY_FOR, NoReply, call, client_address
from flight_server.shell import Address, ControlConfig, parse_address
from protocol import ConfigError, ControlReply

EXIT_OK = 0
EXIT_ERROR_REPLY = 1
EXIT_USAGE = 2
EXIT_NO_REPLY = 3

STATUS_ORDER = ("tick", "compute_us", "mocap", "dac", "latency_us", "estimate")


# --------------------------------------------------------------------------- formatting


def fmt_value(v: Any) -> str:
    """A compact human-readable value: floats to 4 significant digits, lists inline."""
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        if v != 0.0 and (abs(v) >= 1e6 or abs(v) < 1e-3):
            return f"{v:.3e}"
        return f"{v:.4g}"
    if isinstance(v, list):
        if all((isinstance(x, int | float) and not isinstance(x, bool)) or x is None
               for x in v):
            return "[" + ", ".join(fmt_value(x) for x in v) + "]"
        return ", ".join(fmt_value(x) for x in v)
    if isinstance(v, dict):
        return ", ".join(f"{k}={fmt_value(x)}" for k, x in v.items())
    return str(v)


def table(rows: Sequence[Sequence[str]], indent: str = "") -> list[str]:
    """Left-aligned columns separated by two spaces."""
    if not rows:
        return []
    width = [max(len(r[i]) for r in rows if i < len(r)) for i in range(max(map(len, rows)))]
    out = []
    for r in rows:
        cells = [c.ljust(width[i]) if i < len(r) - 1 else c for i, c in enumerate(r)]
        out.append(indent + "  ".join(cells).rstrip())
    return out


def _flat(d: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.extend(_flat(v, f"{prefix}{k}."))
        else:
            out.append((f"{prefix}{k}", v))
    return out


def format_mapping(result: dict[str, Any], order: Sequence[str] = ()) -> str:
    """Scalars first as `key  value`, then one titled block per nested object."""
    scalars = [(k, v) for k, v in result.items() if not isinstance(v, dict)]
    blocks = [k for k in order if isinstance(result.get(k), dict)]
    blocks += [k for k, v in result.items() if isinstance(v, dict) and k not in blocks]
    lines = table([[k, fmt_value(v)] for k, v in scalars])
    for k in blocks:
        lines.append("")
        lines.append(k)
        lines.extend(table([[sk, fmt_value(sv)] for sk, sv in _flat(result[k])], "  "))
    return "\n".join(lines)


def format_list(result: dict[str, Any]) -> str:
    """`list` reply: a table of trajectories (dicts) or names, then anything else."""
    key = next((k for k, v in result.items() if isinstance(v, list)), None)
    if key is None:
        return format_mapping(result)
    items = result[key]
    lines: list[str] = []
    if items and all(isinstance(x, dict) for x in items):
        cols: list[str] = []
        for x in items:
            cols.extend(c for c in x if c not in cols)
        lines = table([cols] + [[fmt_value(x.get(c)) for c in cols] for x in items])
    else:
        lines = [fmt_value(x) for x in items] or [f"(no {key})"]
    rest = {k: v for k, v in result.items() if k != key}
    if rest:
        lines += ["", format_mapping(rest)]
    return "\n".join(lines)


def format_reply(cmd: str, rep: ControlReply) -> str:
    if not rep.ok:
        return f"error: {rep.error}"
    result = rep.result or {}
    if cmd in ("status", "watch"):
        return format_mapping(result, STATUS_ORDER)
    if cmd == "list":
        return format_list(result)
    body = format_mapping(result)
    return f"ok: {cmd}" + (f"\n{body}" if body else "")


# --------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="flightctl", description="Operate the flight server.")
    p.add_argument("--config", required=True, help="the server's TOML config")
    p.add_argument("--json", action="store_true", help="print the reply as JSON")
    p.add_argument("--timeout", type=float, default=0.5, help="per attempt (s)")
    p.add_argument("--retries", type=int, default=2, help="re-sends on timeout")
    p.add_argument("--busy-for", type=float, default=BUSY_FOR,
                   help="s to keep retrying while the server answers busy / rate limited")
    p.add_argument("--address", help="override the control address (host:port)")
    # `--json` after the command too (`flightctl status --json`); SUPPRESS keeps a global
    # `--json` given before the command when the sub-command does not repeat it
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--json", action="store_true", default=argparse.SUPPRESS,
                        help="print the reply as JSON")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    for name, text in [("status", "mode, timing, mocap, DAC, estimate"),
                       ("list", "available trajectories"),
                       ("arm", "enable the actuators at zero thrust"),
                       ("disarm", "back to IDLE"),
                       ("takeoff", "take off and hover"),
                       ("hover", "hold position"),
                       ("queue", "the primitive flying and those queued after it"),
                       ("land", "land and stop"),
                       ("abort", "fall back: recover upright, then land (disarm on the ground)"),
                       ("kill", "zero the actuators now"),
                       ("reset", "leave KILLED (back to IDLE)"),
                       ("reload", "read the references and policies again (on the ground, "
                                  "disarmed)")]:
        sub.add_parser(name, help=text, parents=[common])
    hb = sub.add_parser("heartbeat", help="tell the operator watchdog you are there (once, "
                        "or every --every s until interrupted)", parents=[common])
    hb.add_argument("--every", type=float, default=0.0,
                    help="s between heartbeats (0: send one and exit)")
    hb.add_argument("--count", type=int, default=0, help="stop after N (0: never)")
    fly = sub.add_parser("fly", help="fly a trajectory (from HOVER: its airborne part; "
                         "several names: one after the other)", parents=[common])
    fly.add_argument("name")
    fly.add_argument("more", nargs="*", metavar="NAME", help="queued after the first")
    fly.add_argument("--rate", type=int, help="controller rate (Hz), e.g. 500")
    fly.add_argument("--controller", choices=("nn", "baseline"), help="policy or fallback")
    w = sub.add_parser("watch", help="status, refreshed", parents=[common])
    w.add_argument("--interval", type=float, default=0.5, help="s between updates")
    w.add_argument("--count", type=int, default=0, help="stop after N updates (0: never)")
    w.add_argument("--heartbeat", action="store_true",
                   help="also send a heartbeat each update (this terminal keeps the operator "
                        "watchdog fed)")
    return p


def _args_for(ns: argparse.Namespace) -> dict[str, Any]:
    if ns.cmd != "fly":
        return {}
    args: dict[str, Any] = {"name": " ".join([ns.name, *ns.more])}
    if ns.rate is not None:
        args["rate_hz"] = ns.rate
    if ns.controller is not None:
        args["controller"] = ns.controller
    return args


def _emit(ns: argparse.Namespace, cmd: str, rep: ControlReply, out: TextIO) -> None:
    if ns.json:
        obj: dict[str, Any] = (rep.result or {}) if rep.ok else \
            {"ok": False, "error": rep.error}
        out.write(json.dumps(obj, sort_keys=False) + "\n")
    else:
        out.write(format_reply(cmd, rep) + "\n")
    out.flush()


def main(argv: Sequence[str] | None = None, out: TextIO | None = None,
         err: TextIO | None = None) -> int:
    out = out or sys.stdout
    err = err or sys.stderr
    ns = build_parser().parse_args(argv)
    try:
        cfg = ControlConfig.load(ns.config)
        address = cfg.address
        if ns.address:
            address = parse_address(ns.address, "--address")
    except ConfigError as exc:
        err.write(f"flightctl: {exc}\n")
        return EXIT_USAGE
    address = client_address(address)
    try:
        if ns.cmd == "watch":
            return _watch(ns, address, cfg.secret, out)
        if ns.cmd == "heartbeat" and ns.every > 0:
            return _heartbeats(ns, address, cfg.secret, out)
        rep = call(address, cfg.secret, ns.cmd, _args_for(ns), timeout=ns.timeout,
                   retries=ns.retries, busy_for=ns.busy_for)
    except NoReply as exc:
        err.write(f"flightctl: {exc}\n")
        return EXIT_NO_REPLY
    _emit(ns, ns.cmd, rep, out if rep.ok or ns.json else err)
    return EXIT_OK if rep.ok else EXIT_ERROR_REPLY


def _heartbeats(ns: argparse.Namespace, address: Address, secret: bytes,
                out: TextIO) -> int:
    """`heartbeat --every S`: one every S s until interrupted (or --count); a heartbeat
    that gets no reply is reported and the next one sent (the server's watchdog, not this
    loop, decides when the robot lands)."""
    n, code = 0, EXIT_OK
    try:
        while True:
            t0 = time.monotonic()
            try:
                rep = call(address, secret, "heartbeat", timeout=ns.timeout,
                           retries=ns.retries, busy_for=0.0)
                code = EXIT_OK if rep.ok else EXIT_ERROR_REPLY
                if not rep.ok:
                    _emit(ns, "heartbeat", rep, out)
            except NoReply as exc:
                out.write(f"flightctl: {exc}\n")
                out.flush()
                code = EXIT_NO_REPLY
            n += 1
            if ns.count and n >= ns.count:
                return code
            time.sleep(max(0.0, ns.every - (time.monotonic() - t0)))
    except KeyboardInterrupt:
        return code


def _watch(ns: argparse.Namespace, address: Address, secret: bytes, out: TextIO) -> int:
    clear = not ns.json and out.isatty()
    n = 0
    code = EXIT_OK
    try:
        while True:
            if ns.heartbeat:
                call(address, secret, "heartbeat", timeout=ns.timeout, retries=ns.retries,
                     busy_for=ns.busy_for)
            rep = call(address, secret, "status", timeout=ns.timeout, retries=ns.retries,
                       busy_for=ns.busy_for)
            if clear:
                out.write("\x1b[H\x1b[2J")
            _emit(ns, "watch", rep, out)
            code = EXIT_OK if rep.ok else EXIT_ERROR_REPLY
            n += 1
            if ns.count and n >= ns.count:
                return code
            if not ns.json:
                out.write("\n")
            time.sleep(ns.interval)
    except KeyboardInterrupt:
        return code


if __name__ == "__main__":
    sys.exit(main())
