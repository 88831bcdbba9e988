#!/usr/bin/env python3
"""Soak test (not in CI): fly the controller against the SITL for N minutes, watch memory and deadlines.

    .venv/bin/python tools/soak.py --minutes 30 --rate 500 [--out soak-out] [--controller mpc]

Starts ``vtol-sitl`` (real time, hovering at 20 m) and ``vtol-companion run --rate HZ --duration N*60
--record OUT/soak.mcap`` with a reference that keeps stepping roll, pitch and yaw rate (0.5 rad/s for
0.5 s every 2 s, the axis rotating) so the MPC works the whole time. Every ``--sample-s`` seconds it reads
the controller's (and the SITL's) resident set size from ``/proc/PID/status``. When the run ends it reads
the finished log: deadline misses and ticks per minute from ``/ctrl/loop``, modes from ``/ctrl/mode``, and
whether the file is finished (not truncated). Prints a table and writes ``OUT/soak.json``.

Judged against: RSS growth < 5 MB (measured from the end of the first minute, after start-up
allocations, to the end), no growth of deadline misses over time (least-squares slope of misses per minute),
and a finished log. Both processes are always reaped (try/finally, SIGTERM then SIGKILL).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
READY_RE = re.compile(r"^vtol-sitl: listening on udpin:([^:]+):(\d+) seed=(\d+)")


def rss_kib(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def load_average() -> float | None:
    try:
        with open("/proc/loadavg") as fh:
            return float(fh.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def reference_spec(duration_s: float, period_s: float = 2.0, step: float = 0.5, hold_s: float = 0.5) -> str:
    axes = ("roll_rate", "pitch_rate", "yaw_rate")
    parts, k, t = [], 0, 1.0
    while t + hold_s < duration_s - 0.5:
        axis = axes[k % 3]
        parts += [f"{axis}={step}@{t:.3f}", f"{axis}=0@{t + hold_s:.3f}"]
        k += 1
        t += period_s
    return ",".join(parts)


def reap(proc: subprocess.Popen | None, timeout_s: float = 30.0) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)


def analyse_log(path: Path, rate_hz: float) -> dict:
    from vtol_companion.recorder import open_log
    from vtol_companion.topics import TOPIC_LOOP, TOPIC_MODE

    log = open_log(path)
    per_min: dict[int, dict[str, int]] = {}
    t_first = None
    modes = []
    for topic, _log_ns, pub_ns, payload in log.messages(topics=[TOPIC_LOOP, TOPIC_MODE]):
        if topic == TOPIC_MODE:
            modes.append({"t_s": payload.get("t_s"), "mode": payload.get("mode"), "reason": payload.get("reason")})
            continue
        if t_first is None:
            t_first = pub_ns
        minute = int((pub_ns - t_first) // 60_000_000_000)
        b = per_min.setdefault(minute, {"ticks": 0, "misses": 0, "skipped": 0, "compute_max_us": 0})
        b["ticks"] += 1
        b["misses"] += bool(payload.get("deadline_miss"))
        b["compute_max_us"] = max(b["compute_max_us"], int(payload.get("compute_ns", 0)) // 1000)
        b["skipped_total"] = int(payload.get("skipped_ticks_total", 0))
    minutes = [per_min[m] | {"minute": m} for m in sorted(per_min)]
    prev = 0
    for b in minutes:
        b["skipped"] = b.pop("skipped_total", prev) - prev
        prev += b["skipped"]
        b["misses"] += b["skipped"]  # skipped ticks are missed deadlines too (the loop counts them so)
    full = [b for b in minutes if b["ticks"] >= 0.5 * 60 * rate_hz]  # drop a partial last minute
    slope = _slope([b["minute"] for b in full], [b["misses"] for b in full])
    summary = log.summary()
    return {
        "finished": not log.truncated,
        "size_bytes": summary.get("size_bytes"),
        "message_count": summary.get("message_count"),
        "per_minute": minutes,
        "misses_total": sum(b["misses"] for b in minutes),
        "ticks_total": sum(b["ticks"] for b in minutes),
        "misses_per_minute_slope": slope,
        "mode_switches": len(modes),
        "modes_first": modes[:5],
    }


def _slope(xs: list[float], ys: list[float]) -> float:
    n = len(xs)
    if n < 2:
        return float("nan")
    mx, my = sum(xs) / n, sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sxx if sxx else float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="soak", description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=30.0)
    p.add_argument("--rate", type=float, default=500.0, help="control rate (Hz)")
    p.add_argument("--controller", choices=("mpc", "lqr"), default="mpc")
    p.add_argument("--out", default="soak-out", help="directory for soak.mcap and soak.json")
    p.add_argument("--sample-s", type=float, default=10.0, help="RSS sampling period")
    p.add_argument("--warmup-s", type=float, default=60.0, help="RSS growth is measured from this point of control")
    args = p.parse_args(argv)
    if args.minutes <= 0 or args.rate <= 0 or args.sample_s <= 0:
        print("soak: error: --minutes, --rate and --sample-s must be positive", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "soak.mcap"
    for stale in (log_path, log_path.with_name(log_path.name + ".part")):
        stale.unlink(missing_ok=True)
    duration_s = args.minutes * 60.0
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    sitl = ctl = None
    samples: list[dict] = []
    sitl_err = open(out / "sitl.stderr", "w")  # noqa: SIM115 - closed in finally
    ctl_err = open(out / "controller.stderr", "w")  # noqa: SIM115
    try:
        sitl = subprocess.Popen(
            [sys.executable, "-m", "sitl_plant", "--listen", "udpin:127.0.0.1:0", "--initial", "hover",
             "--altitude", "20", "--command-timeout", "0.5"],
            stdout=subprocess.PIPE, stderr=sitl_err, text=True, env=env,
        )  # fmt: skip
        m = READY_RE.match(sitl.stdout.readline())
        if not m:
            print("soak: error: vtol-sitl did not start", file=sys.stderr)
            return 1
        port = int(m.group(2))
        ctl = subprocess.Popen(
            [str(BIN / "vtol-companion"), "run", "--connect", f"udpout:127.0.0.1:{port}", "--rate", str(args.rate),
             "--controller", args.controller, "--duration", str(duration_s), "--record", str(log_path),
             "--reference", reference_spec(duration_s)],
            stdout=subprocess.PIPE, stderr=ctl_err, text=True, env=env,
        )  # fmt: skip
        t_launch = time.monotonic()
        t_control = None
        print(f"soak: {args.minutes:g} min at {args.rate:g} Hz ({args.controller}); controller pid {ctl.pid}, "
              f"sitl pid {sitl.pid}, log {log_path}", flush=True)
        next_sample = time.monotonic()
        while ctl.poll() is None:
            now = time.monotonic()
            if t_control is None and "control started" in (out / "controller.stderr").read_text(errors="replace"):
                t_control = now
            if now >= next_sample:
                samples.append({
                    "t_s": round(now - (t_control or t_launch), 1),
                    "control": t_control is not None,
                    "controller_rss_kib": rss_kib(ctl.pid),
                    "sitl_rss_kib": rss_kib(sitl.pid),
                    "loadavg_1min": load_average(),  # the machine is shared: misses depend on it
                })  # fmt: skip
                if len(samples) % 6 == 0 and samples[-1]["controller_rss_kib"]:
                    s = samples[-1]
                    print(f"soak: t={s['t_s']:7.1f} s  controller RSS {s['controller_rss_kib'] / 1024:7.1f} MiB  "
                          f"sitl RSS {(s['sitl_rss_kib'] or 0) / 1024:6.1f} MiB  load {s['loadavg_1min']}", flush=True)
                next_sample += args.sample_s
            time.sleep(min(1.0, max(0.05, next_sample - time.monotonic())))
        ctl_out = ctl.stdout.read()
        rc = ctl.returncode
    finally:
        reap(ctl, timeout_s=60)
        reap(sitl)
        for fh in (sitl_err, ctl_err):
            fh.close()
    ctl_samples = [s for s in samples if s["control"] and s["controller_rss_kib"]]
    base = [s for s in ctl_samples if s["t_s"] >= args.warmup_s]
    result: dict = {
        "minutes": args.minutes,
        "rate_hz": args.rate,
        "controller": args.controller,
        "controller_rc": rc,
        "controller_summary": ctl_out.strip().splitlines(),
        "rss_samples": samples,
    }
    if ctl_samples:
        result["rss_at_control_start_kib"] = ctl_samples[0]["controller_rss_kib"]
        result["rss_end_kib"] = ctl_samples[-1]["controller_rss_kib"]
    loads = [s["loadavg_1min"] for s in ctl_samples if s.get("loadavg_1min") is not None]
    if loads:
        result["loadavg_1min_mean"] = sum(loads) / len(loads)
        result["loadavg_1min_max"] = max(loads)
    if len(base) >= 2:
        result["rss_warm_kib"] = base[0]["controller_rss_kib"]
        result["rss_growth_after_warmup_mib"] = (base[-1]["controller_rss_kib"] - base[0]["controller_rss_kib"]) / 1024
        dt_min = (base[-1]["t_s"] - base[0]["t_s"]) / 60
        result["rss_growth_mib_per_min"] = result["rss_growth_after_warmup_mib"] / dt_min if dt_min > 0 else None
        # end minus start is noisy (the recorder's open chunk comes and goes): the least-squares trend is not
        slope = _slope([b["t_s"] / 60 for b in base], [b["controller_rss_kib"] / 1024 for b in base])
        result["rss_trend_mib_per_min"] = slope
        result["rss_trend_growth_mib"] = slope * dt_min
    final = log_path if log_path.exists() else log_path.with_name(log_path.name + ".part")
    if final.exists():
        result["log"] = str(final)
        result["log_analysis"] = analyse_log(final, args.rate)
    (out / "soak.json").write_text(json.dumps(result, indent=2) + "\n")
    print(format_text(result))
    return 0 if rc == 0 else 1


def format_text(r: dict) -> str:
    head = f"soak: {r['minutes']:g} min at {r['rate_hz']:g} Hz ({r['controller']})"
    lines = [f"{head}, controller exit {r['controller_rc']}"]
    lines += [f"  {ln}" for ln in r.get("controller_summary", [])]
    if "rss_growth_after_warmup_mib" in r:
        lines.append(
            f"RSS: {r['rss_at_control_start_kib'] / 1024:.1f} MiB at control start, "
            f"{r['rss_warm_kib'] / 1024:.1f} MiB after warm-up, {r['rss_end_kib'] / 1024:.1f} MiB at the end: "
            f"growth {r['rss_growth_after_warmup_mib']:.2f} MiB ({r['rss_growth_mib_per_min']:.3f} MiB/min; "
            "target < 5 MB over the run)"
        )
        lines.append(f"RSS least-squares trend after warm-up: {r['rss_trend_mib_per_min']:.3f} MiB/min, "
                     f"{r['rss_trend_growth_mib']:.2f} MiB over the run")
    if "loadavg_1min_mean" in r:
        lines.append(f"machine load (1-min average, 2 cores): mean {r['loadavg_1min_mean']:.2f}, "
                     f"max {r['loadavg_1min_max']:.2f}")
    a = r.get("log_analysis")
    if a:
        lines.append(f"log {r['log']}: finished={a['finished']}, {a['size_bytes']} B, {a['message_count']} messages")
        s = a["misses_per_minute_slope"]
        slope = "n/a (fewer than 2 full minutes)" if s != s else f"{s:.3f} misses/min per min"
        lines.append(f"deadline misses {a['misses_total']} of {a['ticks_total']} ticks; slope {slope}; "
                     f"{a['mode_switches']} mode switches")
        lines.append(" minute  ticks  misses  skipped  compute max (us)")
        for b in a["per_minute"]:
            row = f" {b['minute']:6d} {b['ticks']:6d} {b['misses']:7d} {b['skipped']:8d}"
            lines.append(f"{row} {b['compute_max_us']:10d}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
