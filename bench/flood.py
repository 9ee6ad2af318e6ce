"""A bounded control-port load generator: signed, invalid and garbage datagrams on loopback.

`Flood` runs `flood_worker` in a process of its own, started as

    .venv/bin/python bench/flood.py --flood-worker HOST:PORT [--rate 10000] [--seconds 5]
        [--sources 4] [--seed 0]

with the control secret in the environment variable SOAK_FLOOD_SECRET (hexadecimal), never
on the command line. The worker prints one JSON object with what it sent. It sends to
127.0.0.1 only. Used by bench/control_flood.py and tests/system/test_faults_realtime.py.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # the packages, uninstalled too

from protocol import REPO, encode_request, make_request


def flood_worker(address: tuple[str, int], secret: bytes, rate: float, seconds: float,
                 sources: int, seed: int) -> dict[str, Any]:
    """Send `rate` datagrams/s for `seconds` from `sources` sockets, each bound to its own
    loopback host (127.0.4.1, ...; the control port limits per host): a third valid signed
    requests (fresh nonces), a third invalid (bad MAC, stale, replayed), a third garbage
    bytes. Paced on the monotonic clock in 1 ms batches; bounded by rate x seconds."""
    if not address[0].startswith("127."):
        raise ValueError("the load generator sends to loopback only")
    rng = np.random.default_rng(seed)
    socks = []
    for k in range(sources):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setblocking(False)
        s.bind((f"127.0.4.{k + 1}", 0))   # a loopback host each: a rate-limit bucket each
        socks.append(s)
    replay = encode_request(make_request(secret, "status"))
    counts = {"valid": 0, "invalid": 0, "garbage": 0}
    sent = errors = replies = 0
    t0 = time.monotonic()
    batch = max(1, round(rate * 1e-3))
    n_total = int(rate * seconds)
    i = 0
    while i < n_total:
        kind = i % 6
        if kind in (0, 1):
            data = encode_request(make_request(secret, "status"))
            counts["valid"] += 1
        elif kind in (2, 3):
            if kind == 2:
                data = encode_request(make_request(b"not-the-secret-0123456789", "kill"))
            elif i % 12 == 3:
                data = replay
            else:
                data = encode_request(make_request(secret, "arm", ts=time.time() - 60.0))
            counts["invalid"] += 1
        else:
            data = rng.bytes(int(rng.integers(0, 600)))
            counts["garbage"] += 1
        try:
            socks[i % sources].sendto(data, address)
            sent += 1
        except OSError:
            errors += 1
        i += 1
        if i % batch == 0:
            for s in socks:  # drain replies so the socket buffers never fill
                try:
                    while True:
                        s.recv(65536)
                        replies += 1
                except OSError:
                    pass
            due = t0 + i / rate
            while (d := due - time.monotonic()) > 0:
                time.sleep(d)
    for s in socks:
        s.close()
    return {"sent": sent, "send_errors": errors, "replies": replies, **counts,
            "seconds": round(time.monotonic() - t0, 3)}


class Flood:
    """A bounded control-port load generator in its own process (127.0.0.1 only). The
    secret reaches it through the environment, never the command line."""

    ENV = "SOAK_FLOOD_SECRET"

    def __init__(self, address: tuple[str, int], secret: bytes, rate: float = 10000.0,
                 seconds: float = 6.0, sources: int = 4, seed: int = 0) -> None:
        if not address[0].startswith("127."):
            raise ValueError("the load generator sends to loopback only")
        self.argv = [sys.executable, str(Path(__file__).resolve()), "--flood-worker",
                     f"{address[0]}:{address[1]}", "--rate", str(rate), "--seconds",
                     str(seconds), "--sources", str(sources), "--seed", str(seed)]
        self.env = dict(os.environ, **{self.ENV: secret.hex()})
        self.seconds = seconds
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        self.proc = subprocess.Popen(self.argv, env=self.env, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, cwd=REPO)

    def join(self) -> dict[str, Any]:
        assert self.proc is not None
        try:
            out, err = self.proc.communicate(timeout=self.seconds + 30.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.communicate()
            return {"sent": None, "error": "load generator did not finish"}
        try:
            return dict(json.loads(out.decode().strip().splitlines()[-1]))
        except (ValueError, IndexError):
            return {"sent": None, "error": err.decode()[-500:]}


def add_worker_arguments(ap: argparse.ArgumentParser, hidden: bool = False) -> None:
    """The worker's options on `ap`: --flood-worker HOST:PORT, --rate, --seconds, --sources
    and --seed. hidden: leave them out of --help."""
    def say(text: str) -> str:
        return argparse.SUPPRESS if hidden else text

    ap.add_argument("--flood-worker", metavar="HOST:PORT",
                    help=say("send to this control port (127.0.0.1 only)"))
    ap.add_argument("--rate", type=float, default=10000.0, help=say("datagrams per second"))
    ap.add_argument("--seconds", type=float, default=5.0, help=say("how long to send (s)"))
    ap.add_argument("--sources", type=int, default=4, help=say("sending sockets"))
    ap.add_argument("--seed", type=int, default=0, help=say("seed of the garbage bytes"))


def run_worker(ns: argparse.Namespace) -> int:
    """Send as the parsed worker options say and print the counts as one JSON object."""
    host, _, port = ns.flood_worker.rpartition(":")
    r = flood_worker((host, int(port)), bytes.fromhex(os.environ[Flood.ENV]), ns.rate,
                     ns.seconds, ns.sources, ns.seed)
    print(json.dumps(r))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_worker_arguments(ap)
    ns = ap.parse_args(argv)
    if not ns.flood_worker:
        ap.error("--flood-worker HOST:PORT is required")
    return run_worker(ns)


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["Flood", "add_worker_arguments", "flood_worker", "run_worker"]
