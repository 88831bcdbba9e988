"""The PX4 SITL launcher and fixture: a build folder is checked, an instance starts on its own ports, answers
on its onboard link with its own system id, and is reaped by pid."""

from __future__ import annotations

import os
import socket
import time

import pytest
from proc_helpers import gone

from vtol_companion.errors import ConfigError, LinkError
from vtol_companion.px4_sitl import boot_params_env, find_build, parse_boot_param

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink2

pytestmark = pytest.mark.realtime  # (make test runs these one at a time, after the rest)


def test_find_build_names_what_is_missing(tmp_path):
    with pytest.raises(ConfigError, match="no build folder given"):
        find_build("")
    with pytest.raises(ConfigError, match="no bin/px4"):
        find_build(tmp_path)
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin" / "px4").write_text("")
    with pytest.raises(ConfigError, match=r"etc/init\.d-posix"):
        find_build(tmp_path)
    (tmp_path / "etc" / "init.d-posix").mkdir(parents=True)
    assert find_build(tmp_path) == tmp_path
    outer = tmp_path / "extracted"  # the folder an archive was extracted into holds px4-sitl/
    (outer / "px4-sitl").mkdir(parents=True)
    (tmp_path / "bin").rename(outer / "px4-sitl" / "bin")
    (tmp_path / "etc").rename(outer / "px4-sitl" / "etc")
    assert find_build(outer) == outer / "px4-sitl"


def test_boot_params_are_checked_and_become_px4_param_variables():
    assert boot_params_env({"IMU_GYRO_RATEMAX": 1000, "SIH_KDW": 0.03}) == {
        "PX4_PARAM_IMU_GYRO_RATEMAX": "1000",
        "PX4_PARAM_SIH_KDW": "0.03",  # repr: every digit
    }
    assert parse_boot_param("IMU_INTEG_RATE=1000") == ("IMU_INTEG_RATE", 1000)
    assert parse_boot_param("SIH_KDW=0.03") == ("SIH_KDW", 0.03)
    with pytest.raises(ConfigError, match="expected NAME=VALUE"):
        parse_boot_param("IMU_INTEG_RATE")
    with pytest.raises(ConfigError, match="SIH_KDW: value 'abc' is not a number"):
        parse_boot_param("SIH_KDW=abc")
    with pytest.raises(ConfigError, match="not a PX4 parameter name"):
        boot_params_env({"imu_rate; reboot": 1})
    with pytest.raises(ConfigError, match="not a PX4 parameter name"):
        boot_params_env({"A_NAME_LONGER_THAN_16": 1})
    with pytest.raises(ConfigError, match="finite number"):
        boot_params_env({"SIH_KDW": float("nan")})


def _heartbeat_sysid(port: int, timeout_s: float) -> int | None:
    """Listen where PX4's onboard link sends; the sysid of the first autopilot HEARTBEAT that arrives."""
    mav = mavlink2.MAVLink(None, 250, 191)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))
        s.settimeout(0.2)
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            try:
                data = s.recv(65536)
            except TimeoutError:
                continue
            for msg in mav.parse_buffer(data) or []:
                if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
                    return msg.get_srcSystem()
    return None


@pytest.mark.px4_sitl
@pytest.mark.timeout(90)
def test_px4_instance_answers_on_its_own_port_and_is_reaped(px4_sitl):
    with px4_sitl(params={"SIH_KDW": 0.03}) as px4:  # a boot parameter (PX4_PARAM_*) reaches PX4
        pid = px4.pid
        assert 10 <= px4.instance <= 99
        assert px4.connect_url == f"udpin:127.0.0.1:{px4.companion_port}"
        assert _heartbeat_sysid(px4.companion_port, 10.0) == px4.instance + 1
        assert "PWM_MAIN_FUNC1" in px4.command("param", "show", "PWM_MAIN_FUNC1")
        assert "0.0300" in px4.command("param", "show", "SIH_KDW")
    assert gone(pid)


@pytest.mark.px4_sitl
@pytest.mark.timeout(90)
def test_a_misspelt_boot_parameter_stops_the_start(px4_sitl):
    """PX4's rcS skips a name it does not know; the launcher reads each one back and refuses instead."""
    misspelt = px4_sitl(params={"IMU_GYRO_RATMAX": 1000})
    with pytest.raises(LinkError, match="IMU_GYRO_RATMAX is not a parameter"), misspelt:
        pass
