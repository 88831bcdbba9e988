"""Codec benchmark: the adapter's per-tick MAVLink work, struct fast path beside pymavlink's path in the same run.

Per 500 Hz tick the loop decodes one telemetry datagram (``FrameDecoder.feed``, UDP datagram mode) and packs
one motor command (``FrameEncoder``, per output profile). Both are timed per call with ``perf_counter_ns``,
the fast path (default) beside ``fast_path=False`` (pymavlink's parser and message objects), on the same
inputs, alternating in blocks so that a shared machine's load falls on both alike:

* hot: back-to-back calls (caches warm);
* after a sleep: one call after each ``--codec-sleep-ms`` sleep, round-robin over the variants, which is what
  a fixed-rate loop sees (the vCPU halted in between; caches are cold).

Datagrams: ATTITUDE alone (the common case), ATTITUDE + LOCAL_POSITION_NED (both on the fast path) and
ATTITUDE + ATTITUDE_QUATERNION (the second through pymavlink either way). Figures are median and p99 in us.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from vtol_companion.bench.measure import stats_us

NAME = "codec"
DESCRIPTION = "MAVLink decode of one telemetry datagram and encode of one motor command, fast path beside pymavlink"
BLOCK = 500  # calls per variant before switching to the other in the hot runs


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--codec-calls", type=int, default=10_000, metavar="N", help="calls per variant (10000)")
    p.add_argument("--codec-sleep-ms", type=float, default=1.5, metavar="MS", help="sleep before each cold call (1.5)")
    p.add_argument("--codec-profile", default="hil", help="output profile timed after sleeps (hil)")


# Vehicle telemetry as pymavlink packs it (sysid 1, compid 1, seq 0, 1, 2), as constants because only the adapter
# imports pymavlink in vtol_companion: ATTITUDE(123456 ms, 0.012, -0.034, 1.57, 0.21, -0.13, 0.004),
# LOCAL_POSITION_NED(123456 ms, 1.5, -2.25, -10, 0.1, -0.2, 0.05), ATTITUDE_QUATERNION(123456 ms, 0.7, 0.01,
# -0.02, 0.7, 0.21, -0.13, 0.004; repr_offset_q zero, truncated). _check_frames checks what they decode to.
_ATTITUDE = bytes.fromhex("fd1c00000001011e000040e20100a69b443c96430bbdc3f5c83f3d0a573eb81e05be6f12833bf51b")
_LOCAL_POSITION = bytes.fromhex("fd1c000001010120000040e201000000c03f000010c0000020c1cdcccc3dcdcc4cbecdcc4c3d5360")
_QUATERNION = bytes.fromhex("fd2000000201011f000040e201003333333f0ad7233c0ad7a3bc3333333f3d0a573eb81e05be6f12833b4d7d")
DATAGRAMS = {
    "attitude": (_ATTITUDE, ["ATTITUDE"]),
    "attitude+local_position": (_ATTITUDE + _LOCAL_POSITION, ["ATTITUDE", "LOCAL_POSITION_NED"]),
    "attitude+quaternion": (_ATTITUDE + _QUATERNION, ["ATTITUDE", "ATTITUDE_QUATERNION"]),
}


def _encoders(fast: bool) -> dict[str, Callable[[int], bytes]]:
    from vtol_companion.mavlink.codec import FrameEncoder

    enc = FrameEncoder(1, fast_path=fast)
    c = np.array([0.551, 0.549, 0.552, 0.548])
    target = (1, 1)
    wrench = np.array([0.01, -0.02, 0.003, 0.6])
    return {
        "hil": lambda k: enc.hil_actuator_controls(c, 1_000_000 + 2000 * k, True),
        "px4": lambda k: enc.do_set_actuator(target, c),
        "px4-legacy": lambda k: enc.set_actuator_control_target(target, wrench, 1_000_000 + 2000 * k),
    }


def _variants() -> dict[str, dict[str, Callable[[int], Any]]]:
    """name -> {"fast": call, "pymavlink": call}; each call takes a counter k."""
    from vtol_companion.mavlink.codec import FrameDecoder

    out: dict[str, dict[str, Callable[[int], Any]]] = {}
    for name, (dgram, _) in DATAGRAMS.items():
        pair = {}
        for label, fast in (("fast", True), ("pymavlink", False)):
            dec = FrameDecoder(datagrams=True, fast_path=fast)
            pair[label] = lambda k, dec=dec, dgram=dgram: dec.feed(dgram)
        out[f"decode {name}"] = pair
    fast_enc, slow_enc = _encoders(True), _encoders(False)
    for prof in fast_enc:
        out[f"encode {prof}"] = {"fast": fast_enc[prof], "pymavlink": slow_enc[prof]}
    return out


def _check_same(variants: dict[str, dict[str, Callable[[int], Any]]]) -> None:
    from vtol_companion.errors import VtolError

    for name, pair in variants.items():
        if pair["fast"](0) != pair["pymavlink"](0):
            raise VtolError(f"bench codec: {name}: fast path and pymavlink disagree")
    for name, (_, msg_names) in DATAGRAMS.items():
        frames = variants[f"decode {name}"]["fast"](0)
        if [f.msg_name for f in frames] != msg_names or frames[0].telemetry is None:
            raise VtolError(f"bench codec: datagram {name} does not decode to {msg_names}")


def _hot(pair: dict[str, Callable[[int], Any]], calls: int) -> dict[str, list[int]]:
    clock = time.perf_counter_ns
    times: dict[str, list[int]] = {label: [] for label in pair}
    for fn in pair.values():  # warm-up
        for k in range(200):
            fn(k)
    done = 0
    while done < calls:
        n = min(BLOCK, calls - done)
        for label, fn in pair.items():
            t = times[label]
            for k in range(done, done + n):
                t0 = clock()
                fn(k)
                t.append(clock() - t0)
        done += n
    return times


def _after_sleep(calls: list[tuple[str, Callable[[int], Any]]], n: int, sleep_s: float) -> dict[str, list[int]]:
    clock = time.perf_counter_ns
    times: dict[str, list[int]] = {key: [] for key, _ in calls}
    for k in range(n):
        for key, fn in calls:
            time.sleep(sleep_s)
            t0 = clock()
            fn(k)
            times[key].append(clock() - t0)
    return times


def run(args: argparse.Namespace) -> dict[str, Any]:
    from vtol_companion.errors import ConfigError

    if args.codec_calls < 100 or not args.codec_sleep_ms >= 0:
        raise ConfigError("--codec-calls must be >= 100 and --codec-sleep-ms >= 0")
    variants = _variants()
    cold_enc = f"encode {args.codec_profile}"
    if cold_enc not in variants:
        raise ConfigError(f"--codec-profile: unknown profile {args.codec_profile!r} (hil, px4, px4-legacy)")
    _check_same(variants)
    load0 = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    hot = {}
    for name, pair in variants.items():
        t = _hot(pair, args.codec_calls)
        hot[name] = {label: stats_us(v) for label, v in t.items()}
    cold_names = ["decode attitude", cold_enc]
    calls = [(f"{name}|{label}", variants[name][label]) for name in cold_names for label in ("fast", "pymavlink")]
    t_cold = _after_sleep(calls, args.codec_calls, args.codec_sleep_ms / 1e3)
    cold = {
        name: {label: stats_us(t_cold[f"{name}|{label}"]) for label in ("fast", "pymavlink")} for name in cold_names
    }
    for table in (hot, cold):
        for e in table.values():
            e["speedup_median_x"] = e["pymavlink"]["median_us"] / e["fast"]["median_us"]
    load1 = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    return {
        "calls_per_variant": args.codec_calls,
        "sleep_ms": args.codec_sleep_ms,
        "hot": hot,
        "after_sleep": cold,
        "load_average_1m": load0,
        "load_average_1m_after": load1,
        "cpu_count": os.cpu_count(),
    }


def format_text(r: dict[str, Any]) -> str:
    def load(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.2f}"

    lines = [
        f"MAVLink codec, {r['calls_per_variant']} calls per variant (load average {load(r['load_average_1m'])} ->"
        f" {load(r['load_average_1m_after'])} on {r['cpu_count']} CPUs)",
        f"  {'':36} {'fast median':>12} {'p99':>8}   {'pymavlink median':>16} {'p99':>8}   {'speedup':>7}",
    ]
    for title, table in (("hot", r["hot"]), (f"after a {r['sleep_ms']:g} ms sleep", r["after_sleep"])):
        for name, e in table.items():
            f, s = e["fast"], e["pymavlink"]
            lines.append(
                f"  {name + ' (' + title + ')':36} {f['median_us']:>10.1f}us {f['p99_us']:>6.1f}us"
                f"   {s['median_us']:>14.1f}us {s['p99_us']:>6.1f}us   {e['speedup_median_x']:>6.1f}x"
            )
    return "\n".join(lines)
