"""An airframe file's [controller] table: the tuning that vehicle flies with, under a run config's own fields."""

from __future__ import annotations

from pathlib import Path

import pytest

from vtol_companion.airframe import load_airframe, parse_airframe
from vtol_companion.control.config import ControllerConfig
from vtol_companion.errors import ConfigError
from vtol_companion.runtime.config import load_config, loads_config


def _with_controller_table(tmp_path: Path, table: str) -> Path:
    text = Path(load_airframe("f450").path).read_text()
    p = tmp_path / "tuned.toml"
    p.write_text(text + "\n[controller]\n" + table + "\n")
    return p


def test_defaults_then_the_airframe_then_the_run_config(tmp_path):
    tuned = load_airframe(_with_controller_table(tmp_path, "horizon = 12\nq_rotor_slew = 50.0"))
    assert tuned.controller_tuning == {"horizon": 12, "q_rotor_slew": 50.0}
    flown = load_config().on_airframe(tuned).controller
    assert (flown.horizon, flown.q_rotor_slew) == (12, 50.0)
    assert flown.q_roll_rate == ControllerConfig().q_roll_rate  # not in the airframe: the default
    own = tmp_path / "run.toml"
    own.write_text("[controller]\nq_rotor_slew = 5.0\n")
    flown = load_config(own).on_airframe(tuned).controller
    assert (flown.horizon, flown.q_rotor_slew) == (12, 5.0)  # the run config's field wins, the rest stays
    assert load_config(own).on_airframe(load_airframe("f450")).controller == ControllerConfig(q_rotor_slew=5.0)


def test_px4_sih_quadx_flies_its_own_tuning_which_is_the_px4_sih_preset():
    sih = load_airframe("px4-sih-quadx")
    assert load_config().on_airframe(sih).controller == load_config("px4-sih").on_airframe(sih).controller
    assert load_config().on_airframe(sih).controller != ControllerConfig()
    assert load_config().on_airframe(load_airframe("f450")).controller == ControllerConfig()


def test_a_resolved_config_keeps_its_controller_on_any_airframe(tmp_path):
    """What a log embeds (every field) is flown again as it was, whatever the airframe file says later."""
    sih = load_airframe("px4-sih-quadx")
    resolved = load_config().on_airframe(sih)
    again = loads_config(resolved.to_toml())
    assert again.on_airframe(load_airframe("f450")).controller == resolved.controller
    retuned = load_airframe(_with_controller_table(tmp_path, "q_rotor_slew = 1.0"))
    assert again.on_airframe(retuned).controller == resolved.controller


def test_bad_controller_tables_name_the_airframe_and_the_field(tmp_path):
    unknown = load_airframe(_with_controller_table(tmp_path, "horizn = 12"))
    with pytest.raises(ConfigError, match=r"airframe .*tuned\.toml: \[controller\] table: controller\.horizn"):
        load_config().on_airframe(unknown)
    bad_type = load_airframe(_with_controller_table(tmp_path, 'horizon = "long"'))
    with pytest.raises(ConfigError, match=r"tuned\.toml: \[controller\] table: .*horizon"):
        load_config().on_airframe(bad_type)
    text = Path(load_airframe("f450").path).read_text()
    with pytest.raises(ConfigError, match="field 'controller' must be a table"):
        parse_airframe("controller = 3\n" + text, "x.toml")
    with pytest.raises(ConfigError, match=r"field 'controller\.mpc' must be a value, not a table"):
        parse_airframe(text + "\n[controller.mpc]\nhorizon = 3\n", "x.toml")


def test_evaluate_and_model_fly_the_airframes_tuning_under_the_configs_fields(tmp_path):
    from vtol_companion.cli.cmd_evaluate import _controller_table

    assert _controller_table(None, "f450") == {}  # the defaults: nothing to merge
    sih = _controller_table(None, "px4-sih-quadx")
    assert sih == load_config().on_airframe(load_airframe("px4-sih-quadx")).controller.to_dict()
    own = tmp_path / "run.toml"
    own.write_text("[controller]\nq_rotor_slew = 5.0\n")
    mixed = _controller_table(str(own), "px4-sih-quadx")
    assert (mixed["q_rotor_slew"], mixed["gyro_noise_std_radps"]) == (5.0, 0.3)


def test_the_default_tuning_preset_undoes_every_builtin_airframes_tuning():
    from vtol_companion.airframe import builtin_airframes

    for name in builtin_airframes():
        assert load_config("default-tuning").on_airframe(load_airframe(name)).controller == ControllerConfig(), name
