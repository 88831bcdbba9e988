"""A lossy UDP link between a MAVLink client (the controller) and a server (the SITL) on loopback.

    vtol-lossy-proxy --target 127.0.0.1:14560 [--listen 127.0.0.1:0] \
        --loss 0.1 --delay-ms 5 --jitter-ms 5 [--duplicate 0.01] [--reorder 0.01] [--corrupt 0.001] \
        [--seed 1] [--stats-file stats.json]

The client talks to the listen address (e.g. ``--connect udpout:127.0.0.1:PORT``); every datagram is
forwarded to ``--target`` from a second socket and replies go back to the last client address seen.
Each impairment applies independently per datagram and per direction (``--only up|down`` limits it to one
direction). Delay is ``delay ± jitter`` (uniform), so jitter also reorders; ``--reorder`` additionally
holds a datagram back until the next one in the same direction has gone. ``--loss 1`` cuts the link;
``SIGUSR1`` toggles a full cut at run time (for failsafe tests), ``SIGTERM``/``SIGINT`` end it and print
the counters as one JSON line on stdout (also written to ``--stats-file``).

Prints ``lossy_proxy: listening on HOST:PORT -> HOST:PORT`` (flushed) when ready. Randomness comes from a
seeded ``random.Random``; the seed is printed.

Installed with the package (``vtol-lossy-proxy``, ``python -m sitl_plant.lossy_proxy``), so ``vtol-companion demo
--link-delay-ms`` and ``evaluate --live`` work from an installed copy too; a checkout also has
``python tools/lossy_proxy.py``. Standard library only.
"""

from __future__ import annotations

import argparse
import heapq
import itertools
import json
import random
import select
import signal
import socket
import sys
import time
from dataclasses import asdict, dataclass, field


@dataclass
class Counters:
    received: int = 0
    forwarded: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0
    cut: int = 0


@dataclass
class Impairments:
    loss: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0


@dataclass
class Stats:
    up: Counters = field(default_factory=Counters)  # client -> target
    down: Counters = field(default_factory=Counters)  # target -> client


def _addr(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


def _prob(text: str) -> float:
    v = float(text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"probability must be in [0, 1], got {text!r}")
    return v


def _nonneg(text: str) -> float:
    v = float(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must not be negative, got {text!r}")
    return v


class Proxy:
    def __init__(self, listen: tuple[str, int], target: tuple[str, int], imp: Impairments, only: str, seed: int):
        self.client_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.client_sock.bind(listen)
        self.target_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.target_sock.bind((listen[0], 0))
        self.target = target
        self.client_addr: tuple[str, int] | None = None
        self.imp = imp
        self.only = only
        self.rng = random.Random(seed)
        self.stats = Stats()
        self.cut = False
        self.running = True
        self._queue: list[tuple[float, int, str, bytes]] = []  # (due, tiebreak, direction, data)
        self._tiebreak = itertools.count()
        self._held: dict[str, bytes | None] = {"up": None, "down": None}

    @property
    def address(self) -> tuple[str, int]:
        return self.client_sock.getsockname()

    def _impaired(self, direction: str) -> bool:
        return self.only in ("both", direction)

    def _schedule(self, direction: str, data: bytes, now: float) -> None:
        delay = self.imp.delay_s
        if self.imp.jitter_s:
            delay += self.rng.uniform(-self.imp.jitter_s, self.imp.jitter_s)
        heapq.heappush(self._queue, (now + max(0.0, delay), next(self._tiebreak), direction, data))

    def _ingress(self, direction: str, data: bytes, now: float) -> None:
        c: Counters = getattr(self.stats, direction)
        c.received += 1
        if self.cut:
            c.cut += 1
            return
        if not self._impaired(direction):
            self._schedule(direction, data, now)
            return
        if self.rng.random() < self.imp.loss:
            c.dropped += 1
            return
        if self.imp.corrupt and self.rng.random() < self.imp.corrupt:
            buf = bytearray(data)
            i = self.rng.randrange(len(buf))
            buf[i] ^= 1 << self.rng.randrange(8)
            data = bytes(buf)
            c.corrupted += 1
        copies = 2 if (self.imp.duplicate and self.rng.random() < self.imp.duplicate) else 1
        c.duplicated += copies - 1
        for _ in range(copies):
            if self.imp.reorder and self._held[direction] is None and self.rng.random() < self.imp.reorder:
                self._held[direction] = data
                c.reordered += 1
                continue
            self._schedule(direction, data, now)
            held = self._held[direction]
            if held is not None:
                self._held[direction] = None
                self._schedule(direction, held, now)

    def _flush_due(self, now: float) -> None:
        while self._queue and self._queue[0][0] <= now:
            _, _, direction, data = heapq.heappop(self._queue)
            try:
                if direction == "up":
                    self.target_sock.sendto(data, self.target)
                elif self.client_addr is not None:
                    self.client_sock.sendto(data, self.client_addr)
                else:
                    continue
            except OSError:
                getattr(self.stats, direction).dropped += 1
                continue
            getattr(self.stats, direction).forwarded += 1

    def serve(self) -> None:
        socks = [self.client_sock, self.target_sock]
        while self.running:
            now = time.monotonic()
            timeout = 0.05 if not self._queue else max(0.0, self._queue[0][0] - now)
            try:
                readable, _, _ = select.select(socks, [], [], timeout)
            except InterruptedError:
                continue
            now = time.monotonic()
            for s in readable:
                try:
                    data, addr = s.recvfrom(65535)
                except OSError:
                    continue
                if s is self.client_sock:
                    self.client_addr = addr
                    self._ingress("up", data, now)
                else:
                    self._ingress("down", data, now)
            self._flush_due(time.monotonic())

    def close(self) -> None:
        self.client_sock.close()
        self.target_sock.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="lossy_proxy", description=__doc__.splitlines()[0])
    p.add_argument("--listen", type=_addr, default=("127.0.0.1", 0), help="client-side address (default port 0)")
    p.add_argument("--target", type=_addr, required=True, help="server address HOST:PORT (the SITL)")
    p.add_argument("--loss", type=_prob, default=0.0, help="drop probability per datagram")
    p.add_argument("--delay-ms", type=_nonneg, default=0.0, help="mean one-way delay")
    p.add_argument("--jitter-ms", type=_nonneg, default=0.0, help="uniform ± jitter on the delay")
    p.add_argument("--duplicate", type=_prob, default=0.0, help="duplicate probability")
    p.add_argument("--reorder", type=_prob, default=0.0, help="probability of holding a datagram back one place")
    p.add_argument("--corrupt", type=_prob, default=0.0, help="probability of flipping one bit")
    p.add_argument("--only", choices=("both", "up", "down"), default="both", help="direction(s) to impair")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--stats-file", default="")
    args = p.parse_args(argv)
    imp = Impairments(
        loss=args.loss,
        delay_s=args.delay_ms / 1e3,
        jitter_s=args.jitter_ms / 1e3,
        duplicate=args.duplicate,
        reorder=args.reorder,
        corrupt=args.corrupt,
    )
    try:
        proxy = Proxy(args.listen, args.target, imp, args.only, args.seed)
    except OSError as exc:
        print(f"lossy_proxy: error: cannot bind {args.listen[0]}:{args.listen[1]}: {exc.strerror}", file=sys.stderr)
        return 2

    def _stop(*_: object) -> None:
        proxy.running = False

    def _toggle_cut(*_: object) -> None:
        proxy.cut = not proxy.cut

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGUSR1, _toggle_cut)
    host, port = proxy.address
    print(f"lossy_proxy: listening on {host}:{port} -> {args.target[0]}:{args.target[1]} seed={args.seed}", flush=True)
    try:
        proxy.serve()
    finally:
        proxy.close()
        out = json.dumps(asdict(proxy.stats))
        print(out, flush=True)
        if args.stats_file:
            with open(args.stats_file, "w", encoding="utf-8") as fh:
                fh.write(out + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
