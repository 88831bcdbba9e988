"""Run configuration (TOML, validation, overrides) and the reference-spec parser."""

from __future__ import annotations

import re

import pytest

from vtol_companion.control.types import Reference
from vtol_companion.errors import ConfigError
from vtol_companion.runtime.config import RunConfig, load_config, loads_config, with_overrides
from vtol_companion.runtime.reference import ReferenceSchedule, parse_reference_spec


def test_embedded_default_config_is_the_dataclass_default():
    assert load_config() == RunConfig()


def test_config_round_trips_through_toml():
    cfg = with_overrides(load_config(), loop__rate_hz=500, link__output="px4", run__reference="roll_rate=0.5@1")
    assert loads_config(cfg.to_toml()) == cfg


def test_a_file_overrides_only_what_it_sets(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('[loop]\nrate_hz = 500\n[controller]\nhorizon = 12\n[failsafe]\nhold_s = 1\n')
    cfg = load_config(p)
    assert cfg.loop.rate_hz == 500.0 and cfg.controller.horizon == 12 and cfg.failsafe.hold_s == 1.0
    assert cfg.link == RunConfig().link


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("[loop]\nrate_hz = 'fast'\n", "loop.rate_hz: must be a number, got 'fast'"),
        ("[loop]\nrate_hz = 5\n", "loop.rate_hz: must be in [10, 2000]"),
        ("[loop]\nfrequency = 5\n", "loop.frequency: is not a known field"),
        ("[loop]\nrealtime_priority = 100\n", "loop.realtime_priority: must be in [0, 99]"),
        ("[loop]\ntimer_slack_ns = -1\n", "loop.timer_slack_ns: must be in [0, 5e7]"),
        ("[links]\n", "links: is not a known table"),
        ("[link]\noutput = 'pwm'\n", "link.output: must be one of hil, px4, px4-legacy"),
        ("[link]\nsysid = 300\n", "link.sysid"),
        ("[run]\ncontroller = 'pid'\n", "run.controller"),
        ("[failsafe]\ntelemetry_timeout_s = 0\n", "failsafe.telemetry_timeout_s"),
        ("[recorder]\nkeep = -1\n", "recorder.keep"),
        ("[altitude_hold]\nenabled = 1\n", "altitude_hold.enabled: must be true or false"),
        ("[controller]\nhorizon = 0\n", "controller.horizon"),
        ("[link]\noutput = 'px4'\n[takeoff]\naltitude_m = 1\nspool_up_s = 0.2\n", "takeoff.spool_up_s: must be >= 0.5"),
        ("[loop\n", "not valid TOML"),
    ],
)
def test_bad_fields_name_table_field_and_value(text, words):
    with pytest.raises(ConfigError, match=re.escape(words)):
        loads_config(text)


def test_override_type_errors_are_config_errors():
    with pytest.raises(ConfigError, match=re.escape("loop.rate_hz")):
        with_overrides(load_config(), loop__rate_hz="x")
    assert with_overrides(load_config(), loop__rate_hz=None) == load_config()  # None = option not given


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_config(tmp_path / "nope.toml")


# ---- reference specs -----------------------------------------------------------------------------


def test_reference_schedule_is_piecewise_constant():
    s = ReferenceSchedule.from_spec("roll_rate=0.5@1.0,roll_rate=0@1.5, thrust=1.1@2 ,roll=0.1@2.5,roll=none@3")
    assert s.at(0.0) == Reference()
    assert s.at(0.999).roll_rate_radps == 0.0
    assert s.at(1.0).roll_rate_radps == 0.5
    assert s.at(1.49).roll_rate_radps == 0.5
    assert s.at(1.5).roll_rate_radps == 0.0
    assert s.at(2.0).thrust_frac == 1.1
    assert s.at(2.7).roll_rad == 0.1 and s.at(3.2).roll_rad is None
    assert s.steps("roll_rate") == [(1.0, 0.0, 0.5), (1.5, 0.5, 0.0)]


def test_entries_are_sorted_by_time_and_the_last_at_a_time_wins():
    s = ReferenceSchedule.from_spec("yaw_rate=0.2@2,yaw_rate=0.5@1,yaw_rate=0.7@1")
    assert s.at(1.5).yaw_rate_radps == 0.7 and s.at(2.5).yaw_rate_radps == 0.2
    assert ReferenceSchedule.from_spec(s.spec()).at(1.5) == s.at(1.5)


def test_empty_spec_is_hover():
    assert parse_reference_spec("") == ()
    assert ReferenceSchedule.from_spec(" ").at(5.0) == Reference()


@pytest.mark.parametrize(
    ("spec", "words"),
    [
        ("roll_rat=0.5@1", "unknown name 'roll_rat'"),
        ("roll_rate=0.5", "expected NAME=VALUE@T"),
        ("roll_rate=abc@1", "value 'abc' is not a number"),
        ("roll_rate=0.5@-1", "negative"),
        ("roll_rate=0.5@nan", "not finite"),
        ("roll_rate=50@1", "exceeds"),
        ("thrust=-0.1@1", "thrust"),
        ("thrust=none@1", "only roll, pitch and yaw"),
        ("roll=2@1", "below pi/2"),
        ("roll_rate=0.5@1,,pitch_rate=0@2", "empty entry"),
    ],
)
def test_bad_reference_specs(spec, words):
    with pytest.raises(ConfigError, match=re.escape(words)):
        parse_reference_spec(spec)


def test_a_built_in_preset_loads_by_name_and_an_unknown_name_lists_them(tmp_path, monkeypatch):
    from vtol_companion.runtime.config import load_config, preset_names

    assert {"default", "px4-sih"} <= set(preset_names())
    cfg = load_config("px4-sih")
    assert cfg.controller.q_rotor_slew == 1000.0 and cfg.controller.gyro_noise_std_radps == 0.3
    assert cfg.loop == load_config().loop  # a preset sets only what it names
    monkeypatch.chdir(tmp_path)
    (tmp_path / "px4-sih").write_text("[loop]\nrate_hz = 100\n")  # a file of that name wins over the preset
    assert load_config("px4-sih").loop.rate_hz == 100
    presets = r"\(built-in presets: default, default-tuning, px4-sih"
    with pytest.raises(ConfigError, match=r"--config nosuch: file not found " + presets):
        load_config("nosuch")


@pytest.mark.parametrize("command", [["run"], ["evaluate"], ["model"]])
def test_the_config_help_names_every_built_in_preset(command, capsys):
    from pathlib import Path

    from vtol_companion.cli import main

    presets = sorted(p.stem for p in (Path(__file__).resolve().parents[1] / "vtol_companion/configs").glob("*.toml"))
    with pytest.raises(SystemExit):
        main([*command, "--help"])
    text = re.sub(r"\s+", " ", capsys.readouterr().out)
    for name in presets:
        assert re.search(rf"preset[^.]*\b{re.escape(name)}\b", text), (command, name)
