"""The fixed-rate loop: absolute monotonic deadlines, drain -> core -> one motor command -> record.

Tick k is due at ``t_start + k * period`` on the monotonic clock, so timing errors never accumulate. The
wait sleeps until ``spin_margin`` before the deadline and spins the rest (a Linux ``sleep`` overshoots). Each
tick drains every pending frame without blocking, runs the pure
:class:`~vtol_companion.runtime.core.ControlCore`, sends exactly one motor command, does the link
housekeeping that is due, and hands every frame, topic and its own timing to the recorder (non-blocking).
Before control the same loop identifies the vehicle, requests the streams, waits for ATTITUDE and arms;
after it, it disarms. ``stop()`` (SIGINT/SIGTERM) ends control at the next tick through the same path.
"""

from __future__ import annotations

import gc
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from vtol_companion import topics
from vtol_companion.errors import LinkError
from vtol_companion.mavlink.adapter import CommandOutcome, MavlinkAdapter, RxFrame
from vtol_companion.mavlink.codec import MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_SET_MESSAGE_INTERVAL
from vtol_companion.runtime import realtime
from vtol_companion.runtime.core import ControlCore, TickOutput
from vtol_companion.runtime.handback import (
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_NAV_TAKEOFF,
    MAV_CMD_REQUEST_MESSAGE,
    MSG_ID_HEARTBEAT,
    SHADOW_TAKEOFF,
    mode_params,
    run_handback,
)
from vtol_companion.runtime.landing import LandingExit
from vtol_companion.runtime.loop_types import Clock, LoopSettings, LoopStats, Recorder, RunResult, SystemClock
from vtol_companion.runtime.outcome import STOP_AUTOPILOT_DISARMED
from vtol_companion.runtime.phases import PHASE_FLY, PHASE_LANDED, PHASE_SPOOL_UP
from vtol_companion.telemetry import Attitude
from vtol_companion.topics import TOPIC_LINK_COMMAND, TOPIC_LINK_STATUS, TOPIC_LOOP

GIL_SWITCH_INTERVAL_S = 0.0002  # see ControlLoop.run

# phases with the vehicle on the ground, where the take-off gate (not the in-flight check) judges the outputs
AIRBORNE_EXEMPT = (PHASE_SPOOL_UP, PHASE_LANDED)


class ControlLoop:
    def __init__(
        self,
        core: ControlCore,
        adapter: MavlinkAdapter,
        settings: LoopSettings,
        *,
        recorder: Recorder | None = None,
        clock: Clock | None = None,
        keep_ticks: bool = False,
        on_event: Callable[[str], None] | None = None,
        on_status: Callable[[dict], None] | None = None,
    ) -> None:
        self.core = core
        self.adapter = adapter
        self.s = settings
        self.rec = recorder
        # the recorder's one-call-per-tick entry (vtol_companion.recorder); any other Recorder gets single calls
        self._record_tick = getattr(recorder, "record_tick", None)
        self.clock = clock or SystemClock()
        # Log epoch: Unix time anchored once, advanced by the monotonic clock (docs/conventions.md).
        self._epoch_ns = self.clock.unix_ns() - self.clock.monotonic_ns()
        self.keep_ticks = keep_ticks
        self.on_event = on_event or (lambda _msg: None)
        self.on_status = on_status  # called with the /link/status payload, once a second
        self._controlling = False  # status lines only once control runs (start-up says what it waits for)
        self.stats = LoopStats()
        self._stop = False
        self._stop_reason = ""
        self._pending: list[RxFrame] = []  # drained but not yet handed to the core
        self.rx_frames_total = 0  # frames handed to the core, in /mavlink/rx order
        self._outcomes: list[str] = []
        self._next_status_ns = 0
        self.recorder_error = ""
        self._core_error_since: int | None = None
        self._stop_mono_ns: int | None = None  # when the run decided to end (the hand-back is timed from it)
        self._end_reason = ""
        self._takeoff_refused = False  # the take-off gate kept the vehicle on the ground: disarm, no hand-back
        self._vehicle_is_disarmed = False  # it disarmed during control: nothing to hand back or disarm
        self._disarm_sent = False  # the loop asked for a disarm (landed, or the failsafe's idle)
        self.last_motor_cmd: np.ndarray | None = None  # the hand-back holds it until it relays the autopilot
        self.watchdog: Any = None  # runtime/watchdog.Watchdog: ticked per tick, released after a clean end

    # ---- public ---------------------------------------------------------------------------------
    def stop(self, reason: str = "stop") -> None:
        """Async-signal-safe: only sets a flag (and notes the time), the loop acts on it at the next tick."""
        if self._stop_mono_ns is None:
            self._stop_mono_ns = self.clock.monotonic_ns()
        self._stop = True
        self._stop_reason = reason

    def log_ns(self, mono_ns: int) -> int:
        return self._epoch_ns + mono_ns

    def run(self) -> RunResult:
        ticks: list[TickOutput] = []
        stopped_by = "stop"
        # With writer = "thread" the recorder's thread runs Python (JSON encoding) under the GIL; with CPython's
        # default 5 ms switch interval a tick waking from its sleep can wait that long for the GIL. 0.2 ms bounds
        # the wait. (The default writer process holds no GIL here; the setting is then harmless.)
        switch_interval_s = sys.getswitchinterval()
        sys.setswitchinterval(min(switch_interval_s, GIL_SWITCH_INTERVAL_S))
        sched = realtime.NOTHING_APPLIED
        try:
            # for the whole run (connect, arm, fly, disarm): the same thread timing in every phase
            sched = realtime.apply(self.s.timer_slack_ns, self.s.realtime_priority)
            for note in sched.notes:
                self.on_event(note)
            if not self._prepare():
                return RunResult(self.stats, self._stop_reason or "stop", self._outcomes, ticks)
            stopped_by = self._control(ticks)
            self._end_reason = stopped_by
        except BaseException as exc:
            self._end_reason = f"exception: {type(exc).__name__}: {exc}"[:200]
            raise
        finally:
            sys.setswitchinterval(switch_interval_s)
            try:
                self._finish()
                if self.watchdog is not None:
                    self.watchdog.release()  # handed back or disarmed: nothing left for it to do
            finally:
                realtime.restore(sched)
        return RunResult(self.stats, stopped_by, self._outcomes, ticks)

    # ---- helpers --------------------------------------------------------------------------------
    def _core_error(self, deadline: int, exc: Exception) -> None:
        """Count a control-core error; say the first of a spell; end the run once the spell outlasts the hold."""
        self.stats.core_errors += 1
        if self._core_error_since is None:
            self._core_error_since = deadline
            self.on_event(f"error: control core raised {type(exc).__name__}: {exc}; level hover command")
        elif deadline - self._core_error_since > self.s.core_error_hold_ns:
            self.stop("core_error")

    def _wait_until(self, deadline_mono: int) -> int:
        clock = self.clock
        remaining = deadline_mono - clock.monotonic_ns()
        if remaining > self.s.spin_margin_ns:
            clock.sleep_ns(remaining - self.s.spin_margin_ns)
        now = clock.monotonic_ns()
        while now < deadline_mono:
            now = clock.monotonic_ns()
        return now

    def _drain(self, now_mono: int) -> list[RxFrame]:
        log_now = self.log_ns(now_mono)
        frames = self.adapter.drain(log_now)
        if self.rec is not None:
            self._record_rx(frames, [], log_now)
        self._flush_tx(log_now)
        return frames

    def _record_rx(self, frames: list[RxFrame], drained_tx: list[bytes], log_ns: int) -> None:
        """Record one drain: every rx frame (raw and decoded), then what the drain itself sent."""
        rec = self.rec
        assert rec is not None
        for rx in frames:
            f = rx.frame
            rec.raw("rx", f.raw, log_ns, log_ns)
            rec.decoded(f.sysid, f.compid, f.msg_name, f.fields, f.seq, log_ns, log_ns)
        for buf in drained_tx:
            rec.raw("tx", buf, log_ns, log_ns)

    def _flush_tx(self, log_now: int) -> None:
        sent = self.adapter.take_tx()
        if self.rec is not None:
            for buf in sent:
                self.rec.raw("tx", buf, log_now, log_now)

    def _service(self, now_mono: int) -> list[CommandOutcome]:
        log_now = self.log_ns(now_mono)
        self.adapter.service(log_now)
        self._flush_tx(log_now)
        outs = self.adapter.take_outcomes()
        self._record_outcomes(outs, log_now)
        if (self.rec is not None or self.on_status is not None) and log_now >= self._next_status_ns:
            self._next_status_ns = log_now + 1_000_000_000
            self._check_recorder()
            status = self.adapter.status(log_now)
            status.update({f"core_{k}": v for k, v in self.core.counters.items()})
            status.update(self.core.link_timing())  # the round trip: TIMESYNC, the estimator's delay
            status["deadline_misses"] = self.stats.deadline_misses
            status["mode"] = self.core.mode
            if self.rec is not None:
                self.rec.record(TOPIC_LINK_STATUS, status, log_now, log_now)
            if self.on_status is not None and self._controlling:
                self.on_status(status)
        return outs

    def _record_outcomes(self, outs: list[CommandOutcome], log_now: int) -> None:
        """Say and log (``/link/command``) the COMMAND_ACK outcomes of one drain."""
        for o in outs:
            text = o.describe()
            self._outcomes.append(text)
            self.on_event(text)
            if self.rec is not None:
                self.rec.record(
                    TOPIC_LINK_COMMAND,
                    {
                        "command": o.command,
                        "result": -1 if o.result is None else o.result,
                        "text": text,
                        "attempts": o.attempts,
                        "elapsed_ns": o.elapsed_ns,
                    },
                    log_now,
                    log_now,
                )

    def _check_recorder(self) -> None:
        """Say once (and keep flying) when the recorder failed, e.g. disk full or an I/O error."""
        if self.rec is None or self.recorder_error:
            return
        err = self.rec.stats().get("error") or ""
        if err:
            self.recorder_error = str(err)
            self.on_event(f"warning: recorder failed ({err}); flying on without a log from here")

    def _prepare(self) -> bool:
        """Identify the vehicle, request streams, wait for ATTITUDE, arm. False if stopped meanwhile."""
        period = self.s.period_ns
        t_begin = self.clock.monotonic_ns()
        deadline = t_begin
        phase = "identify"
        arm_sent = False
        attitude_request_done = False
        att_senders: set[int] = set()  # sysids that sent ATTITUDE as the autopilot, before or after identification
        self.on_event(
            f"waiting for a HEARTBEAT from an autopilot (compid {self.adapter.config.target_compid}) on "
            f"{self.adapter.link.url}"
        )
        while not self._stop:
            deadline += period
            now = self._wait_until(deadline)
            frames = self._drain(now)
            self._pending.extend(frames)
            outs = self._service(now)
            waited = now - t_begin
            # (a lockstep plant sends its first ATTITUDE only once, possibly before its HEARTBEAT: remember it)
            target_compid = self.adapter.config.target_compid
            att_senders.update(
                rx.frame.sysid
                for rx in frames
                if isinstance(rx.frame.telemetry, Attitude) and rx.frame.compid == target_compid
            )
            has_att = self.adapter.vehicle_sysid in att_senders
            if phase == "identify":
                if self.adapter.identified:
                    self.on_event(f"vehicle sysid {self.adapter.vehicle_sysid} found")
                    self.adapter.request_streams(self.log_ns(now))
                    self.on_event(f"waiting for ATTITUDE from sysid {self.adapter.vehicle_sysid}")
                    phase, t_phase = "streams", now
                elif waited > self.s.connect_timeout_ns:
                    raise LinkError(
                        f"{self.adapter.link.url}: no HEARTBEAT from an autopilot (compid "
                        f"{self.adapter.config.target_compid}) within {self.s.connect_timeout_ns / 1e9:g} s"
                    )
            elif phase == "streams":
                for o in outs:
                    if o.command == MAV_CMD_SET_MESSAGE_INTERVAL:
                        attitude_request_done = True  # the first request is ATTITUDE's (answered or given up)
                        if not o.accepted:
                            self.on_event(f"warning: {o.describe()}")
                # Arm once ATTITUDE flows and its rate request is settled; the other stream requests go on in
                # the background (a refused request is not fatal: the rate check asks again later).
                if has_att and attitude_request_done:
                    phase, t_phase = "arm", now
                elif now - t_phase > self.s.connect_timeout_ns:
                    raise LinkError(
                        f"{self.adapter.link.url}: no ATTITUDE from sysid {self.adapter.vehicle_sysid} within "
                        f"{self.s.connect_timeout_ns / 1e9:g} s of requesting it"
                    )
            elif phase == "arm":
                if not self.s.arm:
                    return True
                if not arm_sent:
                    self.on_event("ATTITUDE flowing; arming (waiting for the COMMAND_ACK)")
                    self.adapter.send_command(MAV_CMD_COMPONENT_ARM_DISARM, [1.0], self.log_ns(now))
                    self._flush_tx(self.log_ns(now))
                    arm_sent = True
                for o in outs:
                    if o.command == MAV_CMD_COMPONENT_ARM_DISARM:
                        if o.accepted:
                            self.on_event("armed")
                            if self.s.handback is not None and self.adapter.config.profile == "px4":
                                # PX4's own controllers must leave their take-off wait (idle thrust) while
                                # we fly, or a hand-back starts from idle: see runtime/handback.py
                                self.adapter.send_command(MAV_CMD_NAV_TAKEOFF, SHADOW_TAKEOFF, self.log_ns(now))
                            return True
                        raise LinkError(f"arming refused: {o.describe()}")
        return False

    def _control(self, ticks: list[TickOutput]) -> str:
        period = self.s.period_ns
        clock = self.clock
        # Start-up (sympy, the controller build) leaves ~10^5 objects; a gen-2 collection walking them during
        # control takes tens to hundreds of ms. Collect once now and move the survivors out of its reach.
        gc.collect()
        gc.freeze()
        t_start = clock.monotonic_ns() + period
        k = 0
        prev_wake: int | None = None
        end_ns: int | None = None  # set at the first tick of the 'fly' phase (after a take-off's climb)
        landing = LandingExit(self.core.phases, check_outputs=self.adapter.config.profile == "px4")
        st = self.stats
        rec = self.rec
        self.on_event("control started")
        self._controlling = True
        wd = self.watchdog
        if wd is not None:
            wd.activate(self.adapter.vehicle_sysid)
        # the autopilot's arming as its HEARTBEAT shows it: once armed during control, a disarm ends the run, when
        # we armed it (with link.arm = false the pilot's arming is the switch: our commands stream before it too)
        last_hb: Any = None
        seen_armed = False
        disarm_seen = False  # a HEARTBEAT showed the vehicle disarmed; the next one decides
        watch_disarm = self.s.arm
        while True:
            deadline = t_start + k * period
            if self._stop:
                if not landing.instead_of(self._stop_reason, deadline, self.on_event):
                    return self._stop_reason or "stop"
                self._stop = False
                self._stop_mono_ns = None
                self._autopilot_lands_too(deadline)
            ending = end_ns is not None and deadline >= end_ns and not landing.active
            if ending:
                if not landing.instead_of("duration", deadline, self.on_event):
                    self._stop_mono_ns = deadline
                    return "duration"
                self._autopilot_lands_too(deadline)
            if landing.timed_out(deadline):
                return "landing_timeout"
            wake = self._wait_until(deadline)
            cpu0 = time.thread_time_ns()
            late = (wake - deadline) // period
            if late >= self.s.max_late_ticks:
                # Far behind (the machine stalled): skip to the next deadline instead of a burst of ticks.
                st.skipped_ticks += int(late)
                st.deadline_misses += int(late)
                k += int(late)
                deadline = t_start + k * period
            # The critical path, rx -> tx: drain, core, send. Recording the frames and building the controller
            # payloads wait until the command is out (same log times as if done in place).
            wake_log_ns = self.log_ns(wake)
            frames = self.adapter.drain(wake_log_ns)
            drain_tx = self.adapter.take_tx()  # e.g. TIMESYNC answers sent while draining
            hb = self.adapter.vehicle_heartbeat
            if watch_disarm and hb is not last_hb:  # (a new HEARTBEAT: 1 Hz, or the one asked for below)
                last_hb = hb
                if hb is not None and hb.armed:
                    seen_armed = True
                    if disarm_seen:
                        disarm_seen = False
                        self.on_event("a HEARTBEAT showed the vehicle disarmed, the next one armed: control goes on")
                elif hb is not None and seen_armed and not disarm_seen:
                    # one HEARTBEAT is no proof (a stray or forged frame with the vehicle's ids ends control for
                    # good, with nothing left to fly): ask the autopilot for a fresh one, which confirms it
                    disarm_seen = True
                    self.adapter.send_command(MAV_CMD_REQUEST_MESSAGE, [float(MSG_ID_HEARTBEAT)], wake_log_ns)
                elif hb is not None and seen_armed:
                    return self._vehicle_disarmed(frames, drain_tx, wake_log_ns, deadline, landing)
            batch = self._pending + frames
            self._pending = []
            self.rx_frames_total += len(batch)
            tick_log_ns = self.log_ns(deadline)
            try:
                tick_ok = False
                try:
                    out = self.core.tick(tick_log_ns, [rx.frame for rx in batch])
                    tick_ok = True
                except Exception as exc:  # a bug in the core must not leave the vehicle without commands
                    out = self.core.fault_tick(tick_log_ns, f"{type(exc).__name__}: {exc}")
                    self._core_error(deadline, exc)
                if out.hand_back and not self._stop:
                    # stale telemetry (the core keeps the level hover) or the attitude beyond the envelope; the
                    # hand-back says its reason when it starts
                    self.stop(out.hand_back_reason)
                cmd = out.motor_cmd_norm
                blocked = landing.takeoff_blocked(
                    out.phase, self.adapter.follow_status(tick_log_ns), self.adapter.follow_distinct_status(tick_log_ns)
                )
                if blocked and not self._stop:
                    # the px4 profile's outputs do not (yet) follow, e.g. PX4 never applied the output functions:
                    # no take-off; the run ends at the next tick. On the ground (not a vehicle that sank during the
                    # spool-up: it flies) idle instead of the climb's first command, which is full thrust and
                    # which PX4 would hold on the outputs that do follow; then a disarm, no hand-back
                    self.on_event("outputs do not follow the commands (ACTUATOR_OUTPUT_STATUS): no take-off")
                    self._takeoff_refused = not self.core.phases.sank_in_spool_up
                    if self._takeoff_refused:
                        cmd = np.zeros_like(cmd)
                    self.stop("outputs_not_following")
                armed = self.adapter.vehicle_heartbeat.armed if self.adapter.vehicle_heartbeat else True
                self.adapter.send_motor_command(cmd, tick_log_ns, armed=armed or not self.s.arm)
                self.last_motor_cmd = cmd
                sent = clock.monotonic_ns()
                sent_unix = clock.unix_ns()
                st.motor_commands += 1
                try:
                    # what the next tick needs of this one (the rotor estimate, the filter's input history), now
                    # that the command is out: off the rx -> tx path
                    self.core.settle()
                    if tick_ok:
                        self._core_error_since = None
                except Exception as exc:
                    # a bug there is a core error like one in the tick: what it failed to take stays pending, so
                    # the next tick raises it again and flies the level hover, and the hold ends the run
                    if tick_ok:  # (a failed tick's error is counted once)
                        self._core_error(deadline, exc)
                # rx->tx: from the start of this tick's drain (which read the newest ATTITUDE) to the command leaving;
                # telemetry age: from the kernel's receive stamp of that frame (UDP only) to the command leaving.
                newest_att = None
                for rx in reversed(frames):
                    if isinstance(rx.frame.telemetry, Attitude):
                        newest_att = rx
                        break
                rx_to_tx = None
                if newest_att is not None:
                    rx_to_tx = sent - wake
                    if newest_att.kernel_rx_unix_ns is not None:
                        st.telemetry_age_ns.append(sent_unix - newest_att.kernel_rx_unix_ns)
                if out.phase not in AIRBORNE_EXEMPT and not self._stop and self.adapter.follow_lost(tick_log_ns):
                    # in the air (or started there) and the rotors are not doing what we command (an output still
                    # on the autopilot's Motor function, say): the autopilot's own mixer must fly them all
                    self.on_event("outputs stopped following the commands (ACTUATOR_OUTPUT_STATUS): handing back")
                    self.stop("outputs_not_following")
                if end_ns is None and self.s.duration_ns and out.phase == PHASE_FLY:
                    end_ns = deadline + self.s.duration_ns
                if out.request_disarm or landing.retry_disarm_due(deadline):
                    params = landing.disarm_params(deadline)
                    forced = len(params) > 1
                    if forced or not landing.autopilot_disagrees(
                        self.adapter.landed_state(tick_log_ns), self.on_event
                    ):
                        note = " (forced: on the ground, motors idle)" if forced else ""
                        self.on_event(f"{out.mode}: {out.reason}; requesting disarm{note}")
                        self.adapter.send_command(MAV_CMD_COMPONENT_ARM_DISARM, params, self.log_ns(sent))
                        self._disarm_sent = True
                if out.mode_changed:
                    self.on_event(f"mode {out.mode}: {out.reason}")
            except BaseException:
                # The frames that led up to a failure (a send error, a raising callback) are the ones the log
                # must keep: record them before the exception leaves the loop.
                if rec is not None:
                    self._record_rx(frames, drain_tx + self.adapter.take_tx(), wake_log_ns)
                raise
            log_now = self.log_ns(sent)
            if rec is None:
                self.adapter.take_tx()
            elif self._record_tick is not None:  # the recorder takes the tick's items in one call
                rx = [(f.raw, f.sysid, f.compid, f.msg_name, f.fields, f.seq) for f in (r.frame for r in frames)]
                self._record_tick(rx, drain_tx, self.adapter.take_tx(), out.records, wake_log_ns, log_now, tick_log_ns)
            else:
                self._record_rx(frames, drain_tx, wake_log_ns)
                self._flush_tx(log_now)
                for topic, payload in out.records:
                    rec.record(topic, payload, log_now, tick_log_ns)
            if landing.disarmed(self._service(sent), deadline, self.on_event):
                return "landed"
            done = clock.monotonic_ns()
            jitter = wake - deadline
            period_meas = 0 if prev_wake is None else wake - prev_wake
            miss = sent > deadline + period
            st.ticks += 1
            if miss:
                st.deadline_misses += 1
            if prev_wake is not None:
                st.period_ns.append(period_meas)
            st.jitter_ns.append(jitter)
            st.compute_ns.append(sent - wake)
            if rx_to_tx is not None:
                st.rx_to_tx_ns.append(rx_to_tx)
            st.modes[out.mode] = st.modes.get(out.mode, 0) + 1
            cpu = time.thread_time_ns() - cpu0
            st.cpu_ns.append(cpu)
            if wd is not None:
                wd.tick(done)
            if rec is not None:
                rec.record(
                    TOPIC_LOOP,
                    topics.loop_payload(
                        out.tick,
                        period_ns=period_meas,
                        jitter_ns=jitter,
                        compute_ns=sent - wake,
                        deadline_miss=miss,
                        deadline_misses_total=st.deadline_misses,
                        rx_to_tx_ns=rx_to_tx,
                        rx_frames_total=self.rx_frames_total,
                        tick_ns=tick_log_ns,
                        skipped_ticks_total=st.skipped_ticks,
                        housekeeping_ns=done - sent,
                        cpu_ns=cpu,
                    ),
                    self.log_ns(done),
                    tick_log_ns,
                )
            if self.keep_ticks:
                ticks.append(out)
            prev_wake = wake
            k += 1

    def _vehicle_disarmed(
        self, frames: list[RxFrame], drain_tx: list[bytes], wake_log_ns: int, deadline: int, landing: LandingExit
    ) -> str:
        """Two HEARTBEATs in a row show the vehicle disarmed during control: the stop reason. No motor command
        goes out from here (so a pilot's re-arm never meets ours), but one idle command where PX4 latches the
        outputs (px4, px4-legacy: an Actuator-Set output keeps its last value across a disarm and gives it again
        at the next arming); no hand-back (nothing armed to hand to) and no disarm of ours in _finish."""
        if self.rec is not None:
            self._record_rx(frames, drain_tx, wake_log_ns)  # (the pending ones were, when drained)
        self._stop_mono_ns = deadline
        self._vehicle_is_disarmed = True
        outs = self.adapter.take_outcomes()  # what this drain answered (the disarm's ACK, say): logged, said
        self._record_outcomes(outs, wake_log_ns)
        latched = self.adapter.config.profile != "hil"
        if latched and self.adapter.encoder is not None:
            now_log = self.log_ns(self.clock.monotonic_ns())
            self.adapter.send_motor_command(np.zeros(self.adapter.airframe.n_rotors), now_log, armed=False)
            self._flush_tx(now_log)
        tail = "; one idle command for PX4's latched outputs" if latched else ""
        if self.core.phases.landed:
            if not landing.disarmed(outs, deadline, self.on_event):
                self.on_event(f"landed and disarmed (the vehicle's HEARTBEAT){tail}")
            return "landed"
        if self._disarm_sent:  # ours: the failsafe's idle after its expired hold
            self.on_event(f"failsafe: the vehicle disarmed as asked (telemetry stale, idle){tail}")
            return "failsafe: disarmed after the hold"
        during = " during the landing, before our touchdown" if landing.active else ""
        self.on_event(f"the autopilot disarmed the vehicle{during} (HEARTBEAT, confirmed): control stopped{tail}")
        return STOP_AUTOPILOT_DISARMED

    def _autopilot_lands_too(self, now_mono: int) -> None:
        """Our own landing starts: PX4 (commanded to take off at arming, for a hand-back) goes to Land as well,
        or its land detector, seeing its own controllers want to climb, never agrees to the disarm."""
        if self.s.handback is not None and self.adapter.config.profile == "px4":
            self.adapter.send_command(MAV_CMD_DO_SET_MODE, mode_params("land"), self.log_ns(now_mono))

    def _finish(self) -> None:
        """Hand the motors back (when configured and the vehicle is armed), or disarm (when we armed) with ACK
        handling and a timeout; keep recording while waiting."""
        hb = self.adapter.vehicle_heartbeat
        if (
            self.s.handback is not None
            and self.adapter.identified
            and self.stats.motor_commands > 0
            and self._end_reason != "landed"
            # never left the ground, and a hand-back could not take over outputs that do not follow: disarm
            and not self._takeoff_refused
            and hb is not None
            and hb.armed
        ):
            stop_ns = self._stop_mono_ns if self._stop_mono_ns is not None else self.clock.monotonic_ns()
            try:
                run_handback(self, self._end_reason or self._stop_reason or "stop", stop_ns)
                return
            except LinkError as exc:
                self.on_event(f"hand-back failed: {exc}; requesting a disarm")
        if not (self.s.arm and self.adapter.identified) or self._vehicle_is_disarmed:
            return  # (after the autopilot's disarm our own could only ever disarm a pilot who re-armed)
        try:
            now = self.clock.monotonic_ns()
            self.adapter.send_command(MAV_CMD_COMPONENT_ARM_DISARM, [0.0], self.log_ns(now))
            self._flush_tx(self.log_ns(now))
            t_end = now + self.s.disarm_timeout_ns
            deadline = now
            while True:
                deadline += self.s.period_ns
                now = self._wait_until(deadline)
                self._drain(now)
                for o in self._service(now):
                    if o.command == MAV_CMD_COMPONENT_ARM_DISARM:
                        self.on_event("disarmed" if o.accepted else f"disarm: {o.describe()}")
                        return
                if now > t_end:
                    self.on_event("disarm: no COMMAND_ACK before the timeout")
                    return
        except LinkError as exc:
            self.on_event(f"disarm failed: {exc}")
