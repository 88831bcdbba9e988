"""The three output profiles (how a normalised motor command c in [0, 1] leaves the companion) and the
output-follow check of the ``px4`` profile.

* ``hil``: HIL_ACTUATOR_CONTROLS with the motor commands (the bundled SITL, PX4 HIL).
* ``px4``: MAV_CMD_DO_SET_ACTUATOR (COMMAND_LONG) with the actuator values of the airframe's command mapping
  (vtol_companion/motor_output.py: value range and motor curve); PX4 ACKs it, but the ACKs are not tracked per
  tick: :class:`OutputFollowCheck` compares ACTUATOR_OUTPUT_STATUS with the values of recent commands.
* ``px4-legacy``: SET_ACTUATOR_CONTROL_TARGET with the normalised wrench M_n (c * c) of
  :func:`legacy_mixer_matrix`, for firmware that mixes itself.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np

from vtol_companion.errors import LinkError
from vtol_companion.motor_output import DEFAULT, OutputMapping, px4_pwm_us
from vtol_companion.telemetry import ActuatorOutputStatus

PROFILES = ("hil", "px4", "px4-legacy")
PX4_MAX_ACTUATORS = 6  # DO_SET_ACTUATOR carries six actuator values


def legacy_mixer_matrix(rotor_positions_m_frd: Sequence[Sequence[float]], spin_signs: Sequence[int]) -> np.ndarray:
    """The px4-legacy normalised wrench matrix M_n (4 x N), applied to c * c (thrust is proportional to c^2).

    Rows: roll -y_i / s_y, pitch x_i / s_x, yaw -spin_i / (N / 2), thrust 1 / N, with s_x and s_y half the sums
    of |x_i| and |y_i| (FRD rotor positions). On a symmetric frame, full thrust on one side of an axis only
    gives +-1 on that axis, and every rotor at full gives thrust 1.
    """
    pos = np.asarray(rotor_positions_m_frd, dtype=float)
    s = np.asarray(spin_signs, dtype=float)
    n = len(s)
    sx = float(np.sum(np.abs(pos[:, 0]))) / 2.0
    sy = float(np.sum(np.abs(pos[:, 1]))) / 2.0
    if sx <= 0 or sy <= 0:
        raise LinkError("px4-legacy profile needs rotors off both body axes (roll and pitch arms)")
    return np.vstack([-pos[:, 1] / sy, pos[:, 0] / sx, -s / (n / 2.0), np.full(n, 1.0 / n)])


class MotorOutput:
    """One output profile for one airframe: a clipped motor command -> (message name, one frame)."""

    def __init__(self, profile: str, airframe: Any) -> None:
        if profile not in PROFILES:
            raise LinkError(f"output profile {profile!r} unknown (use one of {', '.join(PROFILES)})")
        if profile == "px4" and airframe.n_rotors > PX4_MAX_ACTUATORS:
            raise LinkError(
                f"px4 profile drives at most {PX4_MAX_ACTUATORS} actuators, the airframe has {airframe.n_rotors}"
            )
        self.profile = profile
        self.mapping = airframe.output  # the px4 profile's command -> value mapping
        self._legacy_m = (
            legacy_mixer_matrix(
                [r.position_m_frd for r in airframe.rotors], [r.spin_sign_z_frd for r in airframe.rotors]
            )
            if profile == "px4-legacy"
            else None
        )

    def encode(
        self, encoder: Any, target: tuple[int, int], c: Sequence[float], now_ns: int, armed: bool
    ) -> tuple[str, bytes]:
        """``encoder``: a :class:`vtol_companion.mavlink.codec.FrameEncoder` with the companion's identity;
        ``c``: the clipped command, one float per rotor (a list or an array)."""
        if self.profile == "hil":
            return "HIL_ACTUATOR_CONTROLS", encoder.hil_actuator_controls(c, now_ns // 1000, armed)
        if self.profile == "px4":
            return "COMMAND_LONG", encoder.do_set_actuator(target, self.mapping.values(c))
        assert self._legacy_m is not None
        c = np.asarray(c, dtype=float)
        wrench = self._legacy_m @ (c * c)
        return "SET_ACTUATOR_CONTROL_TARGET", encoder.set_actuator_control_target(target, wrench, now_ns // 1000)


class OutputFollowCheck:
    """px4 profile: do the vehicle's outputs (ACTUATOR_OUTPUT_STATUS) show one of the recent commands?

    ``status`` answers for any recent command; ``distinct_status`` only for a command sent in the last
    ``DISTINCT_WINDOW_NS`` whose every rotor is above ``DISTINCT_MIN_C`` and at least ``DISTINCT_OF_MAX`` of the
    largest such command so far (the spool-up ramp's end, not its start): what the take-off needs, because an
    output still driven by the autopilot shows its idle on the ground, which equals the ramp's first commands
    (c 0.2 is 1100 us through the default mapping, PX4's armed idle with PWM_MAIN_MIN 1100)."""

    DISTINCT_MIN_C = 0.2  # every rotor this far above idle,
    DISTINCT_OF_MAX = 0.8  # and this close to the largest command so far
    DISTINCT_WINDOW_NS = 500_000_000  # and the outputs show it within this of its sending

    def __init__(
        self, n_rotors: int, tolerance: float, timeout_ns: int, mapping: OutputMapping = DEFAULT, history: int = 200
    ) -> None:
        """``history``: recent commands an ACTUATOR_OUTPUT_STATUS may show (~1 s of the loop's rate)."""
        self.n_rotors = n_rotors
        self.mapping = mapping
        self.tolerance = tolerance
        self.timeout_ns = timeout_ns
        self._recent_cmds: deque[tuple[int, np.ndarray, bool]] = deque(maxlen=history)  # (sent, values, distinct)
        self._c_low_max = 0.0  # the largest lowest-rotor command so far
        self.outputs_following: bool | None = None
        self._first_motor_cmd_ns: int | None = None
        self._last_follow_ns: int | None = None
        self._last_distinct_ns: int | None = None
        self._last_aos_ns: int | None = None  # the last ACTUATOR_OUTPUT_STATUS that reported every rotor

    def commanded(self, c: np.ndarray, now_ns: int) -> None:
        low = float(np.min(c))
        self._c_low_max = max(self._c_low_max, low)
        distinct = low >= self.DISTINCT_MIN_C and low >= self.DISTINCT_OF_MAX * self._c_low_max
        self._recent_cmds.append((now_ns, self.mapping.values(c), distinct))  # the values sent
        if self._first_motor_cmd_ns is None:
            self._first_motor_cmd_ns = now_ns

    def sent(self, values: np.ndarray, now_ns: int) -> None:
        """Values sent as they are (the hand-back's relay of the autopilot's own Motor outputs)."""
        self._recent_cmds.append((now_ns, np.asarray(values, dtype=float), False))

    def observe(self, aos: ActuatorOutputStatus, now_ns: int) -> None:
        n = self.n_rotors
        if aos.active < n or not self._recent_cmds:
            return
        self._last_aos_ns = now_ns
        vals = np.asarray(aos.actuator[:n])
        tol = self.tolerance
        # Outputs are reported as the values sent (-1..1) or as the PWM PX4 makes of them (1000..2000 us). All
        # recent commands at once: one by one cost ~4 ms per ACTUATOR_OUTPUT_STATUS when none matched (200 of
        # them), which at 250 Hz starved the loop (found by the hand-back, which asks for 250 Hz)
        recent = np.array([v for _, v, _ in self._recent_cmds])
        match = (np.max(np.abs(vals - recent), axis=1) <= tol * 2.0) | (
            np.max(np.abs(vals - px4_pwm_us(recent)), axis=1) <= tol * 1000.0
        )
        if np.any(match):
            self.outputs_following = True
            self._last_follow_ns = now_ns
            window = now_ns - self.DISTINCT_WINDOW_NS
            if any(m and d and t >= window for m, (t, _, d) in zip(match.tolist(), self._recent_cmds, strict=True)):
                self._last_distinct_ns = now_ns

    def lost(self, now_ns: int) -> bool:
        """The outputs are reported (an ACTUATOR_OUTPUT_STATUS within half the timeout) and have shown none of the
        recent commands for ``timeout_ns``: the commands do not reach the rotors. A status stream that stopped
        is not taken for that (it proves nothing either way)."""
        reported = self._last_aos_ns is not None and now_ns - self._last_aos_ns <= self.timeout_ns // 2
        return reported and self.status(now_ns) is False

    def distinct_status(self, now_ns: int) -> bool | None:
        """True when, within ``DISTINCT_WINDOW_NS``, the outputs showed a command well above idle sent in that
        window; False otherwise once commands stream (None before)."""
        if self._first_motor_cmd_ns is None:
            return None
        last = self._last_distinct_ns
        return last is not None and now_ns - last <= self.DISTINCT_WINDOW_NS

    def status(self, now_ns: int) -> bool | None:
        """True when ACTUATOR_OUTPUT_STATUS showed a recent command, False when it has not for ``timeout_ns``
        while commands were streaming, None when undecided."""
        if self._first_motor_cmd_ns is None:
            return None
        ref = self._last_follow_ns if self._last_follow_ns is not None else self._first_motor_cmd_ns
        if now_ns - ref > self.timeout_ns:
            self.outputs_following = False
        return self.outputs_following
