"""vtol-sitl streams its ground truth (HIL_STATE_QUATERNION, as PX4 SITL streams SIH's) when asked
(``[link] truth_rate_hz``); `vtol-log metrics` then judges the steps on the true rates and measures ATTITUDE's
error against the truth. Real processes over UDP, a real MCAP file read back."""

from __future__ import annotations

import json
import subprocess

import pytest
from conftest import start_sitl
from test_hardening_harness import BIN, controller

from vtol_companion.recorder import open_log

pytestmark = [pytest.mark.realtime, pytest.mark.e2e, pytest.mark.timeout(120)]
GYRO_NOISE = 0.07  # rad/s, white, the SITL's --gyro-noise


def test_truth_stream_true_rate_steps_and_the_sensor_error(tmp_path):
    log, cfg = tmp_path / "truth.mcap", tmp_path / "run.toml"
    cfg.write_text("[link]\ntruth_rate_hz = 250.0\n")
    ref = "roll_rate=0.5@1.5,roll_rate=0@2.0"
    with (
        start_sitl(initial="hover", altitude=20, seed=5, gyro_noise=GYRO_NOISE) as (port, _sitl),
        controller(f"udpout:127.0.0.1:{port}", log, "--config", str(cfg), "--rate", "250", "--reference", ref,
                   "--duration", "3") as ctl,  # fmt: skip
    ):
        assert ctl.wait(timeout_s=60) == 0, ctl.stderr[-3000:]
    truth = [p["message"] for t, _l, _p, p in open_log(log).messages() if t.endswith("/1/HIL_STATE_QUATERNION")]
    assert len(truth) > 500, len(truth)
    # the truth is noise-free and where LOCAL_POSITION_NED says (alt = -z in mm)
    assert all(abs(m["alt"] / 1000.0 - 20.0) < 3.0 for m in truth)
    out = subprocess.run([str(BIN / "vtol-log"), "metrics", "--json", str(log)],
                         capture_output=True, text=True, timeout=60, check=True)  # fmt: skip
    metrics = json.loads(out.stdout)
    assert metrics["true_rate_steps"], "no steps measured on the true rates"
    se = metrics["sensor_error"]
    print(f"\nsensor error: {se}")
    # ATTITUDE and the truth leave the SITL in the same datagram: no lag; the error is the SITL's white noise
    assert se["lag_ms"] <= 1.0, se
    for axis in ("roll", "pitch", "yaw"):
        assert se[axis]["std_radps"] == pytest.approx(GYRO_NOISE, rel=0.15), (axis, se)
        assert se[axis]["lowpass_std_radps"] < 0.4 * GYRO_NOISE, (axis, se)  # white: little below 8 Hz
