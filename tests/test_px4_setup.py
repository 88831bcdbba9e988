"""`vtol-companion px4-setup` against PX4's own firmware (SITL): on a fresh PX4 it reports what differs and
changes nothing; --apply sets each parameter with PARAM_SET (INT32 byte-encoded), verified by PX4's echo, and
records the values from before; a second run finds nothing to do; the record restores PX4's defaults."""

from __future__ import annotations

import re
import time

import pytest

from vtol_companion.airframe import load_airframe
from vtol_companion.cli import main
from vtol_companion.mavlink.adapter import AdapterConfig, MavlinkAdapter
from vtol_companion.mavlink.links import open_link
from vtol_companion.px4_setup import load_record

pytestmark = [pytest.mark.realtime, pytest.mark.px4_sitl, pytest.mark.timeout(120)]

PX4_DEFAULTS = {
    "PWM_MAIN_FUNC1": 101, "PWM_MAIN_FUNC2": 102, "PWM_MAIN_FUNC3": 103, "PWM_MAIN_FUNC4": 104,
    "PWM_MAIN_FUNC5": 0, "PWM_MAIN_FUNC6": 0, "PWM_MAIN_FUNC7": 0, "PWM_MAIN_FUNC8": 0,
    "COM_DISARM_PRFLT": 10.0, "COM_DISARM_LAND": 2.0, "COM_RC_IN_MODE": 1,
}


def _px4_value(px4, name: str) -> float:
    out = px4.command("param", "show", name)
    m = re.search(rf"{name} \[[0-9,]+\] : (\S+)", out)
    assert m, out
    return float(m.group(1))


def test_px4_setup_on_a_fresh_px4_then_apply_then_restore(px4_sitl, tmp_path, capsys):
    record = tmp_path / "px4-setup.toml"
    args = ["px4-setup", "--connect", "", "--sitl", "--no-rc", "--airframe", "px4-sih-quadx", "--record", str(record)]
    with px4_sitl() as px4:
        args[2] = px4.connect_url
        assert main(args) == 1  # differs, nothing changed
        out = capsys.readouterr().out
        assert out.count(" differs ") == 11 and "nothing changed" in out and not record.exists()
        assert _px4_value(px4, "PWM_MAIN_FUNC1") == 101

        assert main([*args, "--apply"]) == 0
        out = capsys.readouterr().out
        assert "11 parameters set" in out and "PWM_MAIN_FUNC1 set to 301 (INT32)" in out
        assert _px4_value(px4, "PWM_MAIN_FUNC1") == 301 and _px4_value(px4, "COM_RC_IN_MODE") == 4
        assert _px4_value(px4, "PWM_MAIN_FUNC8") == 104  # Motor 4 mirrored for the hand-back
        assert _px4_value(px4, "COM_DISARM_PRFLT") == -1.0
        rec = load_record(record)
        assert rec.vehicle_sysid == px4.sysid
        assert {name: before for name, before, _type in rec.restore_list()} == PX4_DEFAULTS

        assert main([*args, "--apply"]) == 0  # a second apply: nothing to do, the record keeps the defaults
        assert "nothing to change" in capsys.readouterr().out
        assert load_record(record) == rec

        # what a hand-back does: set every recorded parameter back to its value from before
        adapter = MavlinkAdapter(open_link(px4.connect_url), load_airframe("px4-sih-quadx"), AdapterConfig())
        try:
            t_end = time.monotonic() + 10
            while not adapter.identified and time.monotonic() < t_end:
                adapter.drain(time.monotonic_ns())
                adapter.service(time.monotonic_ns())
                time.sleep(0.01)
            for name, before, type_name in rec.restore_list():
                assert adapter.set_param(name, before, type_name).ok
        finally:
            adapter.close()
        assert {name: _px4_value(px4, name) for name in PX4_DEFAULTS} == PX4_DEFAULTS
