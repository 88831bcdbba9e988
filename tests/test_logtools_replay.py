"""A real flight (vtol-companion run against the vtol-sitl subprocess over UDP loopback, recorded to MCAP),
then vtol-log on it: replay determinism, counterfactual replay, truncated replay, summary/plot on real data."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import start_sitl
from proc_helpers import run_exit_code_for

from vtol_companion.control.mpc import MpcController
from vtol_companion.logtools.cli import main
from vtol_companion.logtools.replay import RecordedOutcomes, replay_log
from vtol_companion.recorder import open_log

pytestmark = [pytest.mark.realtime, pytest.mark.e2e]  # (its flights are real-time: ticks and rise are asserted)

REFERENCE = "roll_rate=0.5@0.5,roll_rate=0@1.0,pitch_rate=0.5@1.2,pitch_rate=0@1.7"
DURATION_S = 2.2
_RUN_CLI = "import sys; from vtol_companion.cli import main; sys.exit(main(sys.argv[1:]))"


@pytest.fixture(scope="module")
def sitl_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One recorded MPC flight with roll- and pitch-rate steps (shared by the tests of this module)."""
    path = tmp_path_factory.mktemp("flight") / "flight.mcap"
    with start_sitl(initial="hover", altitude=10, seed=5) as (port, _proc):
        res = subprocess.run(
            [sys.executable, "-c", _RUN_CLI, "run", "--connect", f"udpout:127.0.0.1:{port}",
             "--controller", "mpc", "--reference", REFERENCE, "--duration", str(DURATION_S),
             "--record", str(path), "--quiet", "--no-handback"],
            capture_output=True, text=True, timeout=90,
        )
    assert path.exists()
    assert res.returncode == run_exit_code_for(path), res.stderr[-2000:]
    return path


def test_replay_with_the_recorded_controller_and_config_is_identical(sitl_flight: Path) -> None:
    r = replay_log(open_log(sitl_flight))
    assert r["same_control"] and not r["truncated"]
    assert r["ticks_compared"] >= 0.5 * DURATION_S * 250  # a loaded machine may skip ticks; most are there
    assert r["ticks_compared"] == r["ticks_replayed"]
    assert r["max_abs_diff"] == 0.0 and r["ticks_differing"] == 0 and r["mode_mismatches"] == 0
    assert r["identical"] is True and r["output"] is None


def test_replay_cli_exits_0_when_identical_and_1_when_a_same_config_replay_differs(
    sitl_flight: Path, tmp_path: Path, capsys
) -> None:
    """vtol-log replay gates CI: the real flight replays identically (exit 0); the same flight with one
    recorded motor command altered (a copy of every record, metadata and attachment) does not (exit 1)."""
    from vtol_companion.recorder import open_recorder

    assert main(["replay", str(sitl_flight)]) == 0
    assert "IDENTICAL" in capsys.readouterr().out
    log = open_log(sitl_flight)
    tampered = tmp_path / "tampered.mcap"
    rec = open_recorder(tampered, metadata=dict(log.metadata), attachments=dict(log.attachments), writer="thread")
    rec.start()
    altered = 0
    for topic, log_ns, pub_ns, payload in log.messages():
        if isinstance(payload, bytes):
            rec.raw("rx" if topic == "/mavlink/rx" else "tx", payload, log_ns, pub_ns)
            continue
        if topic == "/ctrl/command" and not altered and payload["tick"] >= 200:
            payload = dict(payload, motor_cmd_norm=[c + 0.01 for c in payload["motor_cmd_norm"]])
            altered = 1
        rec.record(topic, payload, log_ns, pub_ns)
    rec.close()
    assert altered and rec.stats()["dropped"] == 0
    assert main(["replay", str(tampered)]) == 1
    out = capsys.readouterr().out
    assert "NOT identical" in out and "1/" in out


def test_replay_cli_counterfactual_lqr_writes_a_new_mcap(sitl_flight: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "cf.mcap"
    code = main(["replay", str(sitl_flight), "--controller", "lqr", "-o", str(out), "--json"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    r = json.loads(captured.out)
    assert r["controller"] == "lqr" and r["recorded_controller"] == "mpc" and not r["same_control"]
    live_modes = [p["mode"] for *_x, p in open_log(sitl_flight).messages("/ctrl/command")]
    # every tick the MPC flew is an LQR tick now; failsafe ticks (late telemetry on a loaded machine) stay
    assert r["mode_mismatches"] == live_modes.count("mpc") > 0
    assert r["output"] == str(out)
    log = open_log(out)
    assert not log.truncated and log.metadata["vtol_companion.replay"]["controller"] == "lqr"
    replayed = [p for *_x, p in log.messages("/replay/ctrl/command")]
    recorded = [p for *_x, p in log.messages("/ctrl/command")]
    diffs = [p for *_x, p in log.messages("/replay/diff")]
    assert len(replayed) == r["ticks_replayed"] and len(recorded) == len(diffs) == r["ticks_compared"]
    assert {p["mode"] for p in replayed} - {"failsafe", "idle"} == {"lqr"}
    worst = max(d["max_abs_diff"] for d in diffs)
    assert worst == pytest.approx(r["max_abs_diff"])


def test_replay_of_a_truncated_flight_is_identical_up_to_the_cut(sitl_flight: Path, tmp_path: Path) -> None:
    data = sitl_flight.read_bytes()
    cut = tmp_path / "cut.mcap.part"
    cut.write_bytes(data[: int(len(data) * 0.5)])
    r = replay_log(open_log(cut))
    full = replay_log(open_log(sitl_flight))
    assert r["truncated"] and 0 < r["ticks_compared"] < full["ticks_compared"]
    assert r["max_abs_diff"] == 0.0 and r["identical"]


def test_summary_and_plot_on_the_real_flight(sitl_flight: Path, tmp_path: Path, capsys) -> None:
    assert main(["summary", str(sitl_flight), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    ticks = s["topics"]["/ctrl/command"]["count"]
    assert s["topics"]["/ctrl/loop"]["count"] == ticks == s["loop"]["ticks"]
    assert s["topics"]["/mavlink/1/1/ATTITUDE"]["count"] > 0.5 * ticks
    assert s["modes"]["switches"][0]["mode"] == "mpc" and s["recorder"]["dropped"] == 0
    assert main(["metrics", str(sitl_flight), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    rate_steps = [(x["axis"], x["to"]) for x in m["steps"] if x["kind"] == "rate"]
    assert rate_steps == [("roll", 0.5), ("roll", 0.0), ("pitch", 0.5), ("pitch", 0.0)]
    assert m["mpc"]["ticks"] > 0.5 * ticks and m["constraints"]["motor_cmd_out_of_range"] == 0
    png = tmp_path / "flight.png"
    assert main(["plot", str(sitl_flight), "-o", str(png)]) == 0
    assert png.read_bytes()[:4] == b"\x89PNG"


class _FakeSolver:
    def __init__(self) -> None:
        self.max_iter_calls: list[int] = []

    def update_settings(self, **kw) -> None:
        self.max_iter_calls.append(kw["max_iter"])


class _FakeMpc:
    set_iteration_limit = MpcController.set_iteration_limit  # the real mapping onto the (fake) solver

    def __init__(self) -> None:
        self.resets = 0
        self._solver = _FakeSolver()
        self.config = type("Cfg", (), {"osqp_max_iter": 200})()
        self._daqp = None  # qp_solver = "osqp": no DAQP beside it

    def reset(self) -> None:
        self.resets += 1


def test_clock_ended_solves_are_found_by_solve_time_and_rerun_to_the_same_iterate() -> None:
    from vtol_companion.logtools.replay import LiveSolve, clock_ended_solves

    recorded = {
        1: {"mpc_status": "solved", "mpc_iterations": 35, "mpc_solve_time_s": 0.0006},  # converged in time
        3: {"mpc_status": "time_limit", "mpc_iterations": 17, "mpc_solve_time_s": 0.0021},
        4: {"mpc_status": "solved_inaccurate", "mpc_iterations": 40, "mpc_solve_time_s": 0.0030},
        5: {"mpc_status": "solved", "mpc_iterations": 23, "mpc_solve_time_s": 0.0025},  # passed the check at the cut
        6: {"mpc_status": "max_iter", "mpc_iterations": 200, "mpc_solve_time_s": 0.0015},  # deterministic
        9: {"reason": "mpc:time_limit"},  # an older log: no MPC outcome recorded
    }
    live = clock_ended_solves(recorded, time_limit_s=0.002)
    assert live == {3: LiveSolve("time_limit", 17), 4: LiveSolve("solved_inaccurate", 40),
                    5: LiveSolve("solved", 23), 9: LiveSolve("time_limit", None)}
    mpc = _FakeMpc()
    outcomes = RecordedOutcomes(live, mpc)
    drawn = []
    for tick in range(12):
        outcomes.core_tick = tick
        drawn.append(outcomes.draw())
    # a failed live outcome is re-imposed; a live "solved" at the cut is left to the solver (same iterate)
    assert [t for t, f in enumerate(drawn) if f == "time_limit"] == [3, 4, 9]
    # OSQP reports n for a time-out in iteration n + 1: rerun to n + 1, restore the configured 200 after
    assert mpc._solver.max_iter_calls == [18, 200, 41, 200, 24, 200]
    assert mpc.resets == 1  # no iteration count for tick 9 (older log): warm start dropped before tick 10
    assert outcomes.iteration_limited == 3 and outcomes.injected == {"time_limit": 3}


def test_replay_with_another_config_file_reports_the_difference(sitl_flight: Path, tmp_path: Path, capsys) -> None:
    text = open_log(sitl_flight).metadata["vtol_companion.run"]["config_toml"]
    assert "r_input = 2.0" in text
    cfg = tmp_path / "heavier_r.toml"
    cfg.write_text(text.replace("r_input = 2.0", "r_input = 10.0"))
    code = main(["replay", str(sitl_flight), "--config", str(cfg)])
    out = capsys.readouterr().out
    assert code == 0
    assert "differs" in out and f"config {cfg}" in out
    written = sitl_flight.with_name("flight-replay-mpc.mcap")
    assert f"wrote {written}" in out and written.exists()
    diffs = [p["max_abs_diff"] for *_x, p in open_log(written).messages("/replay/diff")]
    assert max(diffs) > 1e-3  # a 10x input weight changes the commands during the steps


def test_metrics_from_the_log_agree_with_the_metrics_of_the_flight_in_memory(tmp_path: Path) -> None:
    """Fly in-process (keep every TickOutput), then compare vtol-log metrics on the recorded MCAP with
    vtol_companion.metrics applied, as the evaluation does, to the flight's own arrays."""
    import numpy as np

    from vtol_companion import metrics
    from vtol_companion.logtools.flight import load_flight
    from vtol_companion.logtools.stepmetrics import flight_metrics
    from vtol_companion.runtime.config import load_config, with_overrides
    from vtol_companion.runtime.session import open_session

    path = tmp_path / "inproc.mcap"
    with start_sitl(initial="hover", altitude=10, seed=11) as (port, _proc):
        cfg = with_overrides(load_config(), link__connect=f"udpout:127.0.0.1:{port}", run__controller="mpc",
                             run__reference="roll_rate=0.5@0.4,roll_rate=0@0.9", run__duration_s=1.4,
                             recorder__path=str(path), handback__enabled=False)
        session = open_session(cfg, keep_ticks=True)
        try:
            result = session.run()
        finally:
            final = session.close()
    assert final == path
    ticks = [t for t in result.ticks if t.state is not None]
    t0 = result.ticks[0].tick_ns
    t = np.array([(x.tick_ns - t0) / 1e9 for x in ticks])
    p = np.array([x.state.p_radps for x in ticks])
    ref = np.array([x.reference.roll_rate_radps for x in ticks])
    on = np.nonzero(ref == 0.5)[0]
    t_step, t_end = t[on[0]], t[on[-1]]
    expected = metrics.step_metrics(t, p, 0.5, t_step, r_initial=0.0, t_end_s=t_end).to_dict()

    logged = flight_metrics(load_flight(open_log(path)))
    step = next(s for s in logged["steps"] if s["axis"] == "roll" and s["kind"] == "rate" and s["to"] == 0.5)
    assert step["t_step_s"] == t_step and step["hold_s"] == pytest.approx(t_end - t_step)
    for key, value in expected.items():
        assert step[key] == value, key  # identical: same samples, same definitions
    assert expected["rise_time_s"] is not None  # the flight really responded


def test_replay_is_identical_through_many_live_solver_time_outs(tmp_path: Path) -> None:
    """A run whose OSQP time limit is half a percent of the period (20 us at 250 Hz, below the cost of most
    constrained solves of the blocked layout): most constrained solves are cut off by the wall clock at a
    machine-dependent iteration. Replay must still give identical commands (it reruns each
    such solve to the live iterate from the recorded iteration count)."""
    from dataclasses import replace

    from vtol_companion.runtime.config import load_config

    base = load_config()
    cfg = tmp_path / "tight.toml"
    cfg.write_text(replace(base, controller=replace(base.controller, time_limit_fraction=0.005)).to_toml())
    path = tmp_path / "timeouts.mcap"
    with start_sitl(initial="hover", altitude=10, seed=3, noise=0.2) as (port, _proc):
        res = subprocess.run(
            [sys.executable, "-c", _RUN_CLI, "run", "--connect", f"udpout:127.0.0.1:{port}", "--config", str(cfg),
             "--reference", "roll_rate=1.5@0.3,roll_rate=0@0.9,pitch_rate=-1.5@1.0,pitch_rate=0@1.5",
             "--duration", "1.8", "--record", str(path), "--quiet", "--no-handback"],
            capture_output=True, text=True, timeout=90,
        )
    assert res.returncode == run_exit_code_for(path), res.stderr[-2000:]
    r = replay_log(open_log(path))
    assert r["live_clock_dependent_outcomes"] >= 5, r  # the machinery was exercised
    assert r["reproduced_by_iteration_count"] == r["live_clock_dependent_outcomes"]
    assert r["max_abs_diff"] == 0.0 and r["mode_mismatches"] == 0 and r["identical"], r


def test_replay_refuses_a_config_with_another_loop_rate(sitl_flight: Path, tmp_path: Path, capsys) -> None:
    text = open_log(sitl_flight).metadata["vtol_companion.run"]["config_toml"]
    cfg = tmp_path / "fast.toml"
    cfg.write_text(text.replace("rate_hz = 250.0", "rate_hz = 500.0"))
    assert "rate_hz = 500.0" in cfg.read_text()
    code = main(["replay", str(sitl_flight), "--config", str(cfg)])
    err = capsys.readouterr().err
    assert code == 2 and "loop.rate_hz = 500.0" in err and err.count("\n") == 1


def test_replay_with_a_config_on_another_airframe_flies_that_airframe_and_its_tuning(
    sitl_flight: Path, tmp_path: Path
) -> None:
    """--config naming another airframe: the replayed controller is that vehicle's, with its file's own
    [controller] tuning (not the recorded vehicle's model and tuning under the other vehicle's core)."""
    from vtol_companion.logtools.replay import replay_log
    from vtol_companion.runtime.config import loads_config

    cfg = tmp_path / "on_sih.toml"
    cfg.write_text('[run]\nairframe = "px4-sih-quadx"\n')
    out = tmp_path / "on_sih-replay.mcap"
    result = replay_log(open_log(sitl_flight), config_path=str(cfg), output=out)
    assert not result["same_control"]
    flown = loads_config(open_log(out).metadata["vtol_companion.replay"]["config_toml"])  # what the replay flew
    assert flown.run.airframe == "px4-sih-quadx"
    assert flown.controller.q_rotor_slew == 1000.0  # px4-sih-quadx's own tuning
