"""The stateful MAVLink adapter: identity, heartbeat, stream requests and their supervision, command/ACK
tracking with retries, TIMESYNC, and the output profile, on top of a link and the codec.

Non-blocking throughout, and every time passed in is the caller's clock (log-epoch ns), so the loop owns
the clock and the adapter only keeps state.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vtol_companion.mavlink.codec import (
    MAV_CMD_DO_SET_ACTUATOR,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_IN_PROGRESS,
    FrameDecoder,
    FrameEncoder,
    mav_cmd_name,
    mav_result_name,
    message_id,
)
from vtol_companion.mavlink.links import Link, UdpLink
from vtol_companion.mavlink.params import ParamOutcome, ParamProtocol, get_param, set_param
from vtol_companion.mavlink.profiles import MotorOutput, OutputFollowCheck
from vtol_companion.telemetry import (
    AUTOPILOT_COMPID,
    ActuatorOutputStatus,
    Attitude,
    CommandAck,
    DecodedFrame,
    Heartbeat,
    ParamValue,
    StatusText,
    Timesync,
)

MAV_AUTOPILOT_INVALID = 8
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_LANDED_STATE_UNDEFINED = 0
LANDED_STATE_MAX_AGE_NS = 1_000_000_000  # an EXTENDED_SYS_STATE older than this (5 Hz from PX4) is not news


def _from_an_autopilot(hb: Heartbeat) -> bool:
    """A HEARTBEAT an autopilot sends: not one of a ground station or a companion (ours included) that shares the
    vehicle's ids (MAV_AUTOPILOT_INVALID, MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER): its armed flag is not the
    vehicle's."""
    return hb.autopilot != MAV_AUTOPILOT_INVALID and hb.type not in (MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER)


@dataclass
class RxFrame:
    """A decoded frame plus when this host read it (log-epoch ns) and, for UDP, when the kernel got it."""

    frame: DecodedFrame
    rx_ns: int
    kernel_rx_unix_ns: int | None = None


@dataclass
class PendingCommand:
    command: int
    params: tuple[float, ...]
    first_sent_ns: int
    last_sent_ns: int
    attempts: int = 1


@dataclass
class CommandOutcome:
    command: int
    result: int | None  # None: timed out
    attempts: int
    elapsed_ns: int

    @property
    def accepted(self) -> bool:
        return self.result == MAV_RESULT_ACCEPTED

    def describe(self) -> str:
        name = mav_cmd_name(self.command)
        if self.result is None:
            return f"{name}: no COMMAND_ACK after {self.attempts} attempts"
        return f"{name}: {mav_result_name(self.result)}"


@dataclass
class AdapterConfig:
    sysid: int = 0  # 0: take the vehicle's sysid from its first HEARTBEAT
    target_compid: int = AUTOPILOT_COMPID
    profile: str = "hil"
    rate_hz: float = 250.0
    heartbeat_period_ns: int = 1_000_000_000
    timesync_period_ns: int = 200_000_000  # 5 Hz: the controller's round-trip estimate follows a change in ~1 s
    command_timeout_ns: int = 500_000_000
    command_retries: int = 3
    rate_check_window_ns: int = 2_000_000_000
    rate_min_fraction: float = 0.9
    # further streams to request after ATTITUDE (rate 0 = switch the stream off)
    extra_streams_hz: dict = field(default_factory=lambda: {"LOCAL_POSITION_NED": 50.0})
    follow_tolerance: float = 0.02
    peer_relock_ns: int = 3_000_000_000  # udpin: a peer silent this long may be replaced (vehicle restart)
    signing_key: Any = None  # vtol_companion.security.SigningKey: sign everything, accept only signed frames
    follow_timeout_ns: int = 1_000_000_000
    param_timeout_ns: int = 500_000_000  # PARAM_VALUE wait per attempt (read or set)
    param_retries: int = 5  # attempts per parameter operation


class MavlinkAdapter:
    """Identity, housekeeping and command/ACK handling on top of a :class:`Link`.

    Non-blocking throughout: :meth:`drain` reads and decodes everything pending; :meth:`service` sends
    what is due (heartbeat, TIMESYNC, re-requests, command retries) and returns the frames it sent so the
    caller records them. Times passed in are the caller's clock (log-epoch ns).
    """

    def __init__(self, link: Link, airframe: Any, config: AdapterConfig) -> None:
        self.output = MotorOutput(config.profile, airframe)
        self.link = link
        self.config = config
        self.airframe = airframe
        self.decoder = FrameDecoder(datagrams=isinstance(link, UdpLink), signing_key=config.signing_key)
        self._locks_peer = isinstance(link, UdpLink) and link.listen
        self._peer: Any = None
        self._peer_heard_ns = 0
        self.foreign_source_datagrams = 0
        self._tx_log: list[bytes] = []
        self._stream_queue: list[tuple[str, float]] = []
        self.vehicle_sysid = config.sysid or 0
        self.encoder: FrameEncoder | None = (
            FrameEncoder(config.sysid, signing_key=config.signing_key) if config.sysid else None
        )
        self._anon_encoder: FrameEncoder | None = None  # HEARTBEAT before the vehicle's sysid is known
        self.vehicle_heartbeat: Heartbeat | None = None
        self.last_heartbeat_rx_ns: int | None = None
        # EXTENDED_SYS_STATE's landed_state (MAV_LANDED_STATE_*: PX4's land detector; 5 Hz by default) and when
        self._landed_state: int | None = None
        self._landed_state_ns = 0
        self.pending: dict[int, PendingCommand] = {}
        self.outcomes: deque[CommandOutcome] = deque(maxlen=64)
        self.status_texts: deque[StatusText] = deque(maxlen=32)
        self.tx_counts: dict[str, int] = {}
        self.tx_bytes = 0
        self.tx_failed = 0
        self._next_heartbeat_ns: int | None = None
        self._next_timesync_ns: int | None = None
        self.link_latency_ns: int | None = None  # TIMESYNC round trip / 2
        self._timesync_sent: deque[int] = deque(maxlen=16)
        self._stream_rates: dict[str, float] = {}
        self._rate_window_start_ns: int | None = None
        self._rate_window_count = 0
        self.attitude_rate_hz: float | None = None
        self.rate_rerequests = 0
        self.params = ParamProtocol(config.param_timeout_ns, config.param_retries)
        # px4: recent commands vs ACTUATOR_OUTPUT_STATUS
        self.follow = (
            OutputFollowCheck(
                airframe.n_rotors, config.follow_tolerance, config.follow_timeout_ns, airframe.output,
                history=max(200, math.ceil(config.rate_hz)),  # ~1 s of commands (0.4 s at 500 Hz was 200)
            )
            if config.profile == "px4"
            else None
        )

    # ---- identity -------------------------------------------------------------------------------
    @property
    def target(self) -> tuple[int, int]:
        return (self.vehicle_sysid, self.config.target_compid)

    @property
    def identified(self) -> bool:
        return self.encoder is not None and self.vehicle_heartbeat is not None

    def _adopt_vehicle(self, frame: DecodedFrame, now_ns: int) -> None:
        if frame.compid != self.config.target_compid or not _from_an_autopilot(frame.telemetry):
            return
        if self.vehicle_sysid and frame.sysid != self.vehicle_sysid:
            return
        if not self.vehicle_sysid:
            self.vehicle_sysid = frame.sysid
        if self.encoder is None:
            self.encoder = FrameEncoder(self.vehicle_sysid, signing_key=self.config.signing_key)
        self.vehicle_heartbeat = frame.telemetry
        self.last_heartbeat_rx_ns = now_ns

    def is_vehicle(self, frame: DecodedFrame) -> bool:
        return frame.sysid == self.vehicle_sysid and frame.compid == self.config.target_compid

    # ---- rx --------------------------------------------------------------------------------------
    def drain(self, now_ns: int) -> list[RxFrame]:
        """Read and decode every pending frame (never blocks) and update link state from them.

        On a listening UDP link the adapter locks onto the source address of the first datagram carrying
        the autopilot's HEARTBEAT: commands go there only, and datagrams from any other address are
        dropped and counted (``foreign_source_datagrams``), so a stray or hostile sender can neither inject
        telemetry nor redirect the motor commands. If the locked peer stays silent for
        ``peer_relock_ns`` the next autopilot HEARTBEAT from anywhere re-locks (the vehicle restarted).
        """
        out: list[RxFrame] = []
        for data, kstamp, source in self.link.read_available():
            if self._locks_peer and source is not None:
                if self._peer is not None and source != self._peer:
                    if now_ns - self._peer_heard_ns < self.config.peer_relock_ns:
                        self.foreign_source_datagrams += 1
                        continue
                    frames = self.decoder.feed(data)
                    if not any(self._is_autopilot_heartbeat(f) for f in frames):
                        self.foreign_source_datagrams += 1
                        continue
                    self._lock_peer(source, now_ns)
                else:
                    frames = self.decoder.feed(data)
                    if self._peer is None:
                        if not any(self._is_autopilot_heartbeat(f) for f in frames):
                            # not locked yet: keep the frames (they are recorded) but send nothing back
                            self._record_frames(out, frames, now_ns, kstamp)
                            continue
                        self._lock_peer(source, now_ns)
                    self._peer_heard_ns = now_ns
            else:
                frames = self.decoder.feed(data)
            self._record_frames(out, frames, now_ns, kstamp)
        return out

    def _record_frames(self, out: list[RxFrame], frames: list[DecodedFrame], now_ns: int, kstamp: int | None) -> None:
        for frame in frames:
            out.append(RxFrame(frame, now_ns, kstamp))
            self._observe(frame, now_ns, kstamp)

    def _is_autopilot_heartbeat(self, f: DecodedFrame) -> bool:
        return (
            isinstance(f.telemetry, Heartbeat)
            and _from_an_autopilot(f.telemetry)
            and f.compid == self.config.target_compid
            and (not self.config.sysid or f.sysid == self.config.sysid)
        )

    def _lock_peer(self, source: Any, now_ns: int) -> None:
        self._peer = source
        self._peer_heard_ns = now_ns
        self.link.set_peer(source)  # type: ignore[attr-defined]

    def _observe(self, frame: DecodedFrame, now_ns: int, kernel_rx_ns: int | None = None) -> None:
        tel = frame.telemetry
        if isinstance(tel, Heartbeat):
            self._adopt_vehicle(frame, now_ns)
            return
        if not self.vehicle_sysid or not self.is_vehicle(frame):
            if isinstance(tel, Timesync) and tel.tc1 == 0 and self.encoder is not None:
                self._send_raw("TIMESYNC", self.encoder.timesync(now_ns, tel.ts1))
            return
        if isinstance(tel, Attitude):
            self._rate_window_count += 1
        elif isinstance(tel, CommandAck):
            pend = self.pending.get(tel.command)
            if pend is not None and tel.result != MAV_RESULT_IN_PROGRESS:
                del self.pending[tel.command]
                self.outcomes.append(
                    CommandOutcome(tel.command, tel.result, pend.attempts, now_ns - pend.first_sent_ns)
                )
        elif isinstance(tel, Timesync):
            if tel.tc1 == 0 and self.encoder is not None:  # the vehicle asks: answer with our time
                self._send_raw("TIMESYNC", self.encoder.timesync(now_ns, tel.ts1))
            elif tel.ts1 in self._timesync_sent:
                # The kernel's receive stamp (UDP) is when the reply arrived; the drain can be up to a tick
                # later. Both it and ts1 are Unix-epoch ns (the log epoch is anchored to it once).
                arrived = kernel_rx_ns if kernel_rx_ns is not None and kernel_rx_ns >= tel.ts1 else now_ns
                self.link_latency_ns = (arrived - tel.ts1) // 2
                self._timesync_sent.remove(tel.ts1)
        elif isinstance(tel, StatusText):
            self.status_texts.append(tel)
        elif isinstance(tel, ParamValue):
            self.params.observe(tel, now_ns)
        elif isinstance(tel, ActuatorOutputStatus) and self.follow is not None:
            self.follow.observe(tel, now_ns)
        elif tel is None and frame.msg_name == "EXTENDED_SYS_STATE" and not frame.rejected:
            state = frame.fields.get("landed_state")
            if isinstance(state, int) and state != MAV_LANDED_STATE_UNDEFINED:  # (no land detector: as not streamed)
                self._landed_state, self._landed_state_ns = state, now_ns

    def landed_state(self, now_ns: int, max_age_ns: int = LANDED_STATE_MAX_AGE_NS) -> int | None:
        """The vehicle's MAV_LANDED_STATE (EXTENDED_SYS_STATE) if one arrived within ``max_age_ns``, else None
        (not streamed, or not lately)."""
        if self._landed_state is None or now_ns - self._landed_state_ns > max_age_ns:
            return None
        return self._landed_state

    # ---- tx --------------------------------------------------------------------------------------
    def _send_raw(self, name: str, buf: bytes) -> bytes:
        self._tx_log.append(buf)
        if self.link.write(buf):
            self.tx_counts[name] = self.tx_counts.get(name, 0) + 1
            self.tx_bytes += len(buf)
        else:
            self.tx_failed += 1
        return buf

    def take_tx(self) -> list[bytes]:
        """Frames sent since the last call (housekeeping included), for the recorder."""
        out, self._tx_log = self._tx_log, []
        return out

    def send_heartbeat(self) -> None:
        enc = self.encoder
        if enc is None:
            if self._anon_encoder is None:
                self._anon_encoder = FrameEncoder(255, signing_key=self.config.signing_key)
            enc = self._anon_encoder
        self._send_raw("HEARTBEAT", enc.heartbeat())

    def send_command(self, command: int, params: Sequence[float], now_ns: int) -> None:
        """Send a COMMAND_LONG and track its ACK (one outstanding instance per command id)."""
        assert self.encoder is not None, "send_command before the vehicle was identified"
        self.pending[command] = PendingCommand(command, tuple(float(p) for p in params), now_ns, now_ns)
        self._send_raw("COMMAND_LONG", self.encoder.command_long(self.target, command, params))

    # ---- parameters (mavlink/params.py) ----------------------------------------------------------
    def _send_param(self, name: str, value: float | None, param_type: int) -> None:
        assert self.encoder is not None, "parameter access before the vehicle was identified"
        if value is None:
            self._send_raw("PARAM_REQUEST_READ", self.encoder.param_request_read(self.target, name))
        else:
            self._send_raw("PARAM_SET", self.encoder.param_set(self.target, name, value, param_type))

    def request_param(self, name: str, now_ns: int) -> None:
        """Non-blocking PARAM_REQUEST_READ; the answer arrives in ``take_param_outcomes`` and ``params.values``."""
        self.params.start(name, None, 0, now_ns)
        self._send_param(name, None, 0)

    def send_param_set(self, name: str, value: float, param_type: int, now_ns: int) -> None:
        """Non-blocking PARAM_SET (byte-encoded for integer types), verified by its PARAM_VALUE echo and
        retried (``param_retries``); the outcome arrives in ``take_param_outcomes``."""
        assert self.encoder is not None, "parameter access before the vehicle was identified"
        buf = self.encoder.param_set(self.target, name, value, param_type)  # LinkError before any state change
        self.params.start(name, float(value), param_type, now_ns)
        self._send_raw("PARAM_SET", buf)

    def take_param_outcomes(self) -> list[ParamOutcome]:
        return self.params.take_outcomes()

    def get_param(self, name: str, **kwargs: Any) -> ParamValue:
        """Blocking read for set-up tools (never inside the control loop): see mavlink/params.py."""
        return get_param(self, name, **kwargs)

    def set_param(self, name: str, value: float, param_type: int | str, **kwargs: Any) -> ParamOutcome:
        """Blocking verified set for set-up tools (never inside the control loop): see mavlink/params.py."""
        return set_param(self, name, value, param_type, **kwargs)

    def take_outcomes(self) -> list[CommandOutcome]:
        if not self.outcomes:
            return []
        out = list(self.outcomes)
        self.outcomes.clear()
        return out

    def request_stream(self, msg_name: str, rate_hz: float, now_ns: int) -> None:
        interval_us = -1.0 if rate_hz <= 0 else 1e6 / rate_hz
        self._stream_rates[msg_name] = rate_hz
        self.send_command(MAV_CMD_SET_MESSAGE_INTERVAL, [message_id(msg_name), interval_us], now_ns)

    def request_streams(self, now_ns: int) -> None:
        """ATTITUDE at the loop rate, plus LOCAL_POSITION_NED and (px4) ACTUATOR_OUTPUT_STATUS.

        SET_MESSAGE_INTERVAL is one command id, so these go out one after another as ACKs arrive; see
        :meth:`service`.
        """
        self._stream_queue = [("ATTITUDE", self.config.rate_hz)]
        for name, hz in self.config.extra_streams_hz.items():
            self._stream_queue.append((name, hz))
        if self.config.profile == "px4":
            self._stream_queue.append(("ACTUATOR_OUTPUT_STATUS", min(self.config.rate_hz, 100.0)))
        self._rate_window_start_ns = now_ns
        self._rate_window_count = 0

    def streams_requested(self) -> bool:
        return not self._stream_queue and MAV_CMD_SET_MESSAGE_INTERVAL not in self.pending

    def service(self, now_ns: int) -> None:
        """Housekeeping that is due now: heartbeat, TIMESYNC, queued stream requests, retries, rate check."""
        if self._next_heartbeat_ns is None or now_ns >= self._next_heartbeat_ns:
            self.send_heartbeat()
            self._next_heartbeat_ns = now_ns + self.config.heartbeat_period_ns
        if self.encoder is None:
            return
        if self._next_timesync_ns is None or now_ns >= self._next_timesync_ns:
            self._timesync_sent.append(now_ns)
            self._send_raw("TIMESYNC", self.encoder.timesync(0, now_ns))
            self._next_timesync_ns = now_ns + self.config.timesync_period_ns
        if self._stream_queue and MAV_CMD_SET_MESSAGE_INTERVAL not in self.pending:
            name, hz = self._stream_queue.pop(0)
            self.request_stream(name, hz, now_ns)
        for cmd, pend in list(self.pending.items()) if self.pending else ():  # (every tick: mostly empty)
            if now_ns - pend.last_sent_ns < self.config.command_timeout_ns:
                continue
            if pend.attempts >= self.config.command_retries:
                del self.pending[cmd]
                self.outcomes.append(CommandOutcome(cmd, None, pend.attempts, now_ns - pend.first_sent_ns))
                continue
            pend.attempts += 1
            pend.last_sent_ns = now_ns
            self._send_raw("COMMAND_LONG", self.encoder.command_long(self.target, cmd, pend.params, pend.attempts - 1))
        if self.params.pending:
            self.params.service(now_ns, lambda p: self._send_param(p.name, p.value, p.param_type))
        self._check_rate(now_ns)

    def _check_rate(self, now_ns: int) -> None:
        if self._rate_window_start_ns is None or "ATTITUDE" not in self._stream_rates:
            return
        span = now_ns - self._rate_window_start_ns
        if span < self.config.rate_check_window_ns:
            return
        self.attitude_rate_hz = self._rate_window_count * 1e9 / span
        requested = self._stream_rates["ATTITUDE"]
        # Another client (a ground station) may have reset the rate, or the vehicle dropped it: ask again.
        if self.attitude_rate_hz < self.config.rate_min_fraction * requested and not self._stream_queue:
            self._stream_queue.append(("ATTITUDE", requested))
            self.rate_rerequests += 1
        self._rate_window_start_ns = now_ns
        self._rate_window_count = 0

    def send_motor_command(self, motor_cmd_norm: np.ndarray, now_ns: int, armed: bool = True) -> bytes:
        """Exactly one frame per call, in the configured output profile."""
        assert self.encoder is not None, "motor command before the vehicle was identified"
        # clipped to [0, 1] as Python floats (NaN stays NaN, as np.clip leaves it): np.clip on a 4-vector costs
        # ~2 us per tick, this ~0.3 us, and the encoders pack floats anyway
        c = [0.0 if v < 0.0 else 1.0 if v > 1.0 else v for v in np.asarray(motor_cmd_norm, dtype=float).tolist()]
        name, buf = self.output.encode(self.encoder, self.target, c, now_ns, armed)
        if self.follow is not None:
            # DO_SET_ACTUATOR is ACKed; those ACKs are not tracked per tick (250-500 Hz): the output-follow
            # check on ACTUATOR_OUTPUT_STATUS is what tells whether the outputs move.
            self.follow.commanded(np.array(c), now_ns)
        return self._send_raw(name, buf)

    def send_relay(self, signal: np.ndarray, now_ns: int) -> bytes | None:
        """The hand-back relay: rotor output i gets the signal x_i in [0, 1] that the autopilot's Motor i
        output carries (its own mixer's value, curve already applied): DO_SET_ACTUATOR lo + (hi - lo) x with
        the airframe's output range (PX4 maps it onto the same PWM), HIL_ACTUATOR_CONTROLS x. None: px4-legacy
        (no relay path)."""
        assert self.encoder is not None, "relay before the vehicle was identified"
        x = np.clip(np.asarray(signal, dtype=float), 0.0, 1.0)
        mapping = self.airframe.output
        lo, hi = mapping.range_lo, mapping.range_hi
        if self.config.profile == "hil":  # HIL carries rotor commands: the c that signal x gives on the curve
            c = np.array([mapping.command(lo + (hi - lo) * float(v)) for v in x])
            buf = self.encoder.hil_actuator_controls(c, now_ns // 1000, True)
            return self._send_raw("HIL_ACTUATOR_CONTROLS", buf)
        if self.config.profile != "px4":
            return None
        vals = [lo + (hi - lo) * float(v) for v in x] + [float("nan")] * (6 - len(x))
        if self.follow is not None:
            self.follow.sent(np.array(vals[: len(x)]), now_ns)
        buf = self.encoder.command_long(self.target, MAV_CMD_DO_SET_ACTUATOR, [*vals[:6], 0.0])
        return self._send_raw("COMMAND_LONG", buf)

    def relay_rotor_pwm_us(self, signal: np.ndarray) -> np.ndarray:
        """The rotor outputs' PWM (ACTUATOR_OUTPUT_STATUS) that :meth:`send_relay` of ``signal`` gives."""
        x = np.clip(np.asarray(signal, dtype=float), 0.0, 1.0)
        lo, hi = self.airframe.output.range_lo, self.airframe.output.range_hi
        return 1500.0 + 500.0 * (lo + (hi - lo) * x)  # the PWM of the value (hil: of the rotor command's value)

    def follow_status(self, now_ns: int) -> bool | None:
        """px4 profile: True when ACTUATOR_OUTPUT_STATUS showed a recent command, False when it has not
        for ``follow_timeout`` while commands were streaming, None when undecided (or another profile)."""
        return None if self.follow is None else self.follow.status(now_ns)

    def follow_lost(self, now_ns: int) -> bool:
        """px4 profile: the outputs are reported and have not shown the commands for ``follow_timeout`` (see
        :meth:`~vtol_companion.mavlink.profiles.OutputFollowCheck.lost`); False for another profile."""
        return self.follow is not None and self.follow.lost(now_ns)

    def follow_distinct_status(self, now_ns: int) -> bool | None:
        """px4 profile: the outputs showed a recent command well above idle (what a take-off needs; see
        :class:`~vtol_companion.mavlink.profiles.OutputFollowCheck`); None for another profile."""
        return None if self.follow is None else self.follow.distinct_status(now_ns)

    def status(self, now_ns: int) -> dict:
        hb = self.vehicle_heartbeat
        return {
            "vehicle_sysid": self.vehicle_sysid,
            "vehicle_armed": bool(hb.armed) if hb else False,
            "heartbeat_age_ns": (now_ns - self.last_heartbeat_rx_ns) if self.last_heartbeat_rx_ns else -1,
            "attitude_rate_hz": self.attitude_rate_hz if self.attitude_rate_hz is not None else -1.0,
            "attitude_rate_requested_hz": self._stream_rates.get("ATTITUDE", 0.0),
            "rate_rerequests": self.rate_rerequests,
            "link_latency_ns": self.link_latency_ns if self.link_latency_ns is not None else -1,
            "outputs_following": {True: "yes", False: "no", None: "unknown"}[self.follow_status(now_ns)],
            "rx_frames": self.decoder.counters["frames"],
            "rx_bad_data": self.decoder.counters["bad_data"],
            "rx_nonfinite": self.decoder.counters["nonfinite"],
            "rx_implausible": self.decoder.counters["implausible"],
            # udpin: dropped here once locked; udpout: dropped by the link (not from the address it sends to)
            "rx_foreign_source": self.foreign_source_datagrams + getattr(self.link, "foreign_dropped", 0),
            "rx_signature_rejected": self.decoder.counters["signature_rejected"],
            **{f"signing_{k}": v for k, v in self.decoder.signing_stats().items()},
            "tx_bytes": self.tx_bytes,
            "tx_failed": self.tx_failed,
            "pending_commands": [mav_cmd_name(c) for c in self.pending],
            "pending_params": sorted(self.params.pending),
        }

    def close(self) -> None:
        self.link.close()
