"""vtol-log on synthetic logs written by the real recorder: summary, export, plot, and the truncated, corrupt
and non-MCAP inputs of every command."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from logtools_synthetic import RATE_HZ, write_synthetic_log

from vtol_companion.logtools.cli import main
from vtol_companion.recorder import open_log

COMMANDS = ("summary", "metrics", "plot", "replay", "export")


@pytest.fixture(scope="module")
def flight_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path, _rec = write_synthetic_log(tmp_path_factory.mktemp("logs") / "flight.mcap")
    return path


@pytest.fixture(scope="module")
def truncated_log(flight_log: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The finished log cut at 60 % of its bytes: what a crash mid-chunk-write leaves."""
    data = flight_log.read_bytes()
    path = tmp_path_factory.mktemp("trunc") / "crashed.mcap.part"
    path.write_bytes(data[: int(len(data) * 0.6)])
    return path


def run(argv: list[str], capsys: pytest.CaptureFixture) -> tuple[int, str, str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_summary_text_reports_topics_modes_fallbacks_and_loop(flight_log: Path, capsys) -> None:
    code, out, err = run(["summary", str(flight_log)], capsys)
    assert code == 0 and err == ""
    assert "finished" in out and "TRUNCATED" not in out
    assert "/ctrl/state" in out and " 500 " in out
    assert "mpc -> lqr  (mpc:time_limit)" in out and "mpc:time_limit x3" in out
    assert "deadline misses 5 (0.99 %)" in out  # over the 504 periods that passed: 500 ticks logged + 4 skipped
    assert "airframe    f450" in out


def test_summary_json_is_machine_readable(flight_log: Path, capsys) -> None:
    code, out, _ = run(["summary", str(flight_log), "--json"], capsys)
    assert code == 0
    s = json.loads(out)
    assert s["truncated"] is False
    assert s["topics"]["/ctrl/command"]["count"] == 500
    assert s["topics"]["/ctrl/command"]["rate_hz"] == pytest.approx(RATE_HZ)
    assert s["duration_s"] == pytest.approx(499 / RATE_HZ, abs=1e-3)
    assert s["modes"]["durations_s"]["lqr"] == pytest.approx(3 / RATE_HZ)
    assert s["modes"]["switch_reasons"] == {"mpc->lqr: mpc:time_limit": 1, "lqr->mpc: ok": 1}
    assert s["loop"]["deadline_misses"] == 5 and s["loop"]["deadline_miss_pct"] == pytest.approx(100 * 5 / 504)
    assert s["loop"]["jitter_us"]["max"] == pytest.approx(40.0)
    assert s["solve"]["mpc"]["status"] == {"solved": 497, "time_limit": 3}
    assert s["recorder"]["dropped"] == 0 and s["recorder"]["final"] is True


def test_export_csv_one_file_per_decoded_topic_with_exact_values(flight_log: Path, tmp_path: Path, capsys) -> None:
    out_dir = tmp_path / "csv"
    code, _out, _ = run(["export", str(flight_log), "--format", "csv", "-o", str(out_dir)], capsys)
    assert code == 0
    names = sorted(p.name for p in out_dir.iterdir())
    assert names == ["ctrl_command.csv", "ctrl_loop.csv", "ctrl_mode.csv", "ctrl_reference.csv", "ctrl_solve.csv",
                     "ctrl_state.csv", "recorder_status.csv"]  # raw /mavlink/rx is bytes: not a decoded topic
    with open(out_dir / "ctrl_state.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 500
    assert {"log_time_ns", "publish_time_ns", "p_radps", "rotor_omega_radps[3]", "tick"} <= set(rows[0])
    recorded = [p for *_x, p in open_log(flight_log).messages("/ctrl/state")]
    assert [float(r["p_radps"]) for r in rows] == [p["p_radps"] for p in recorded]  # round-trip exact
    with open(out_dir / "ctrl_reference.csv", newline="") as f:
        ref = next(csv.DictReader(f))
    assert ref["roll_rad"] == ""  # null attitude target -> empty cell


def test_export_default_directory_next_to_the_log(flight_log: Path, tmp_path: Path, capsys) -> None:
    copy = tmp_path / "copy.mcap"
    shutil.copy(flight_log, copy)
    code, _out, _ = run(["export", str(copy)], capsys)
    assert code == 0 and (tmp_path / "copy_csv" / "ctrl_command.csv").exists()


def test_plot_writes_a_png(flight_log: Path, tmp_path: Path, capsys) -> None:
    png = tmp_path / "f.png"
    code, out, _ = run(["plot", str(flight_log), "-o", str(png)], capsys)
    assert code == 0 and str(png) in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


@pytest.mark.parametrize("command", ["summary", "export", "plot", "metrics"])
def test_truncated_log_is_read_by_streaming_and_says_so(truncated_log: Path, tmp_path: Path, command: str,
                                                        capsys) -> None:
    argv = [command, str(truncated_log)]
    if command in ("plot", "export"):
        argv += ["-o", str(tmp_path / ("out.png" if command == "plot" else "csv"))]
    code, out, err = run(argv, capsys)
    assert code == 0, err
    assert "truncated" in err.lower()
    if command == "summary":
        assert "TRUNCATED" in out


def test_truncated_summary_counts_a_prefix(truncated_log: Path, capsys) -> None:
    code, out, _ = run(["summary", str(truncated_log), "--json"], capsys)
    s = json.loads(out)
    assert code == 0 and s["truncated"] is True
    n = s["topics"]["/ctrl/state"]["count"]
    assert 0 < n < 500
    ticks = [p["tick"] for *_x, p in open_log(truncated_log).messages("/ctrl/state")]
    assert ticks == list(range(n))


def _corrupt_copy(src: Path, dst: Path) -> Path:
    data = bytearray(src.read_bytes())
    mid = len(data) // 2
    for i in range(mid, mid + 64):
        data[i] ^= 0xA5
    dst.write_bytes(bytes(data))
    return dst


@pytest.mark.parametrize("command", COMMANDS)
def test_corrupt_non_mcap_missing_and_empty_inputs_give_one_line_and_exit_2(flight_log: Path, tmp_path: Path,
                                                                            command: str, capsys) -> None:
    corrupt = _corrupt_copy(flight_log, tmp_path / "corrupt.mcap")
    text = tmp_path / "notes.mcap"
    text.write_text("this is not an MCAP file\n")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    cases = {corrupt: "corrupt", text: "not an MCAP file", empty: "empty", tmp_path / "missing.mcap": "no such"}
    for path, words in cases.items():
        argv = [command, str(path)]
        if command in ("plot", "export", "replay"):
            argv += ["-o", str(tmp_path / f"out_{command}")]
        code, out, err = run(argv, capsys)
        assert code == 2, (path, out, err)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith(f"vtol-log {command}: error: ") and words in lines[0], err
        assert str(path) in lines[0]


def test_console_script_entry_point(flight_log: Path) -> None:
    exe = Path(sys.executable).with_name("vtol-log")
    argv = [str(exe)] if exe.exists() else [sys.executable, "-m", "vtol_companion.logtools.cli"]
    res = subprocess.run([*argv, "summary", str(flight_log), "--json"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["topics"]["/ctrl/loop"]["count"] == 500
    bad = subprocess.run([*argv, "summary", "/nonexistent/x.mcap"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1


@pytest.mark.parametrize("command", ["plot", "metrics", "replay"])
def test_commands_that_need_controller_topics_say_so(tmp_path: Path, command: str, capsys) -> None:
    from vtol_companion.recorder import open_recorder

    rec = open_recorder(tmp_path / "raw_only.mcap")
    rec.start()
    rec.raw("rx", b"\xfd\x00", 1_000)
    rec.record("/other/topic", {"x": 1}, 2_000)
    path = rec.close()
    argv = [command, str(path)] + (["-o", str(tmp_path / "o.png")] if command == "plot" else [])
    code, _out, err = run(argv, capsys)
    assert code == 2 and err.count("\n") == 1 and "vtol-companion" in err
    # summary and export work on any MCAP file
    assert run(["summary", str(path)], capsys)[0] == 0
    assert run(["export", str(path), "-o", str(tmp_path / "csv")], capsys)[0] == 0


def test_metrics_of_a_first_order_lag_match_the_known_answers(flight_log: Path, capsys) -> None:
    import math

    from logtools_synthetic import BACK_T_S, STEP_T_S, TAU_S

    code, out, _ = run(["metrics", str(flight_log), "--json"], capsys)
    assert code == 0
    r = json.loads(out)
    steps = r["steps"]
    assert [(s["axis"], s["kind"], s["from"], s["to"]) for s in steps] == [("roll", "rate", 0.0, 0.5),
                                                                           ("roll", "rate", 0.5, 0.0)]
    dt = 1.0 / RATE_HZ
    a = math.exp(-dt / TAU_S)  # per-sample decay of the error
    for s, t_step in zip(steps, (STEP_T_S, BACK_T_S), strict=True):
        assert s["t_step_s"] == pytest.approx(t_step)
        # the error after n samples is a**n of the step: first n inside the band, on the tick grid
        assert s["settling_time_5pct_s"] == pytest.approx(math.ceil(math.log(0.05) / math.log(a)) * dt, abs=1e-9)
        assert s["settling_time_s"] == pytest.approx(math.ceil(math.log(0.02) / math.log(a)) * dt, abs=1e-9)
        assert s["rise_time_s"] == pytest.approx(TAU_S * math.log(9), abs=dt)  # 10-90 % of a lag, interpolated
        assert s["overshoot"] == 0.0 and abs(s["steady_state_error"]) < 1e-6
    c = r["constraints"]
    assert c["roll_violation_ticks"] == 0 and c["motor_cmd_out_of_range"] == 0
    assert r["solve"]["mpc"]["not_ok"] == 3 and r["solve"]["mpc"]["solve_time_us"]["max"] == pytest.approx(700.0)
    code, text, _ = run(["metrics", str(flight_log)], capsys)
    assert code == 0 and "roll   rate" in text and "time_limit x3" in text


def test_metrics_rejects_a_bad_min_step(flight_log: Path, capsys) -> None:
    code, _out, err = run(["metrics", str(flight_log), "--min-step", "-1"], capsys)
    assert code == 2 and "--min-step" in err


@pytest.mark.parametrize("axis", ["roll", "yaw"])
def test_metrics_of_a_logged_evaluation_run_agree_with_the_evaluation(tmp_path: Path, axis: str, capsys) -> None:
    """Run one evaluation run (paper Table 1 scenario, noise 0.2), record every tick the supervisor saw and
    decided to MCAP through the recorder, then `vtol-log metrics` must report the evaluation's numbers."""
    from vtol_companion import topics
    from vtol_companion.control.types import Command
    from vtol_companion.evaluation import results, runner
    from vtol_companion.evaluation.scenarios import CampaignSettings, RunSpec, run_seed
    from vtol_companion.recorder import open_recorder

    settings = CampaignSettings()
    spec = RunSpec(controller="mpc", axis=axis, scenario="table1", run_index=0,
                   seed=run_seed(7, "table1", axis, 0), settings=settings)
    _airframe, sup = results.controllers_for(settings.airframe, settings.rate_hz, json.dumps(settings.controller_config,
                                         sort_keys=True), spec.controller, settings.solver_time_limit)
    seen: list[tuple] = []
    original = sup.update

    def recording_update(state, ref) -> Command:
        cmd = original(state, ref)
        seen.append((state, ref, cmd))
        return cmd

    sup.update = recording_update
    try:
        result = runner.run_one(spec)
    finally:
        del sup.update  # back to the class method (the supervisor is cached for other tests)
    dt_ns = round(1e9 / settings.rate_hz)
    rec = open_recorder(tmp_path / "eval.mcap", metadata={"airframe": {"name": settings.airframe}})
    rec.start()
    t0 = 1_700_000_000_000_000_000
    for k, (state, ref, cmd) in enumerate(seen):
        t = t0 + k * dt_ns
        rec.record("/ctrl/state", topics.state_payload(k, state), t, t)
        rec.record("/ctrl/reference", topics.reference_payload(k, ref), t, t)
        rec.record("/ctrl/command", topics.command_payload(k, cmd), t, t)
    path = rec.close()

    code, out, _ = run(["metrics", str(path), "--json"], capsys)
    assert code == 0
    steps = [s for s in json.loads(out)["steps"] if s["axis"] == axis and s["kind"] == "rate"]
    assert len(steps) == 1
    step = steps[0]
    assert step["t_step_s"] == pytest.approx(0.1) and step["to"] == settings.step_radps
    for key, value in result.metrics.items():
        if value is None:
            assert step[key] is None, key
        else:  # same samples and definitions; the time axis differs by float rounding only (k*dt vs k*dt_ns/1e9)
            assert step[key] == pytest.approx(value, abs=1e-12), key
    assert result.metrics["settling_time_s"] is not None  # a real, settled response was compared


def test_a_rate_step_ends_where_an_attitude_target_on_its_axis_takes_over(tmp_path: Path, capsys) -> None:
    """A roll-rate step and its return, then a roll attitude target (the demo's schedule): the rate reference stays
    0 in the log while the attitude loop moves the rate, so the return step's hold ends at the target's start;
    it ran to the end of the flight and its 'overshoot' was the attitude manoeuvre (178 % on the demo's log)."""
    import math

    import numpy as np

    from vtol_companion import topics
    from vtol_companion.control.types import Reference, VehicleState
    from vtol_companion.recorder import open_recorder

    path = tmp_path / "rate-then-attitude.mcap"
    rec = open_recorder(path, metadata={"run": {"controller": "mpc", "rate_hz": "250"}, "airframe": {"name": "f450"}})
    rec.start()
    dt, p, phi = 0.004, 0.0, 0.0
    for k in range(500):  # 2 s
        t = k * dt
        tick_ns = 1_700_000_000_000_000_000 + k * 4_000_000
        target = 0.3 if t >= 1.2 else None  # roll target from 1.2 s; the rate reference stays 0
        ref_p = 0.5 if 0.4 <= t < 0.8 else 0.0
        drive = 8.0 * (target - phi) if target is not None else ref_p  # the attitude loop's rate demand
        state = VehicleState(phi, 0.0, 0.0, p, 0.0, 0.0, np.full(4, 600.0))
        rec.record("/ctrl/state", topics.state_payload(k, state, t_s=t), tick_ns + 50_000, tick_ns)
        ref = Reference(roll_rate_radps=ref_p, roll_rad=target)
        rec.record("/ctrl/reference", topics.reference_payload(k, ref, t_s=t), tick_ns + 50_000, tick_ns)
        p = drive + (p - drive) * math.exp(-dt / 0.02)
        phi += p * dt
    rec.close()
    code, out, _ = run(["metrics", str(path), "--json"], capsys)
    assert code == 0
    rate_steps = [s for s in json.loads(out)["steps"] if s["kind"] == "rate" and s["axis"] == "roll"]
    assert [(s["from"], s["to"]) for s in rate_steps] == [(0.0, 0.5), (0.5, 0.0)]
    back = rate_steps[1]
    assert back["t_step_s"] + back["hold_s"] < 1.2  # held until the target, not through the attitude manoeuvre
    assert back["overshoot"] < 0.05  # a first-order lag: no overshoot of its own
