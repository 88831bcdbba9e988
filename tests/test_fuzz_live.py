"""Hostile and malformed input sent over UDP to live processes: the plant (vtol-sitl) and the controller
(vtol-companion run). Neither may crash, hang or act on an invalid value; rejections are counted.

CI sends VTOL_FUZZ_FRAMES (default 3000) datagrams to each; the full run uses 100000:
``VTOL_FUZZ_FRAMES=100000 .venv/bin/pytest -s tests/test_fuzz_live.py``.
"""

from __future__ import annotations

import math
import os
import socket
import struct
import time
from collections import Counter

import numpy as np
import pytest
from proc_helpers import hover_pwm_us, run_exit_code_for
from test_fuzz_frames import hostile_frames
from test_hardening_harness import controller, free_udp_port, read_flight, sitl, wait_for_line

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink2

pytestmark = [pytest.mark.realtime, pytest.mark.e2e, pytest.mark.slow]

N_FRAMES = int(os.environ.get("VTOL_FUZZ_FRAMES", "3000"))
SEND_RATE = float(os.environ.get("VTOL_FUZZ_RATE", "3000"))  # datagrams per second (paced, not a flood)
C_HOVER = 408.85059229281035 / 580.0  # f450 hover speed / omega_max


class Pilot:
    """A well-behaved client of the plant (sysid 255/190): arms, streams a hover command, reads telemetry."""

    def __init__(self, port: int):
        self.addr = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.seen = Counter()
        self.bad_values: list[str] = []
        self.outputs: list[list[float]] = []
        self.acks: list[tuple[int, int]] = []

    def send(self, msg) -> None:
        self.sock.sendto(bytes(msg.pack(self.mav)), self.addr)

    def arm(self) -> None:
        self.send(mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1.0, 0, 0, 0, 0, 0, 0))

    def hover(self, c: float = C_HOVER) -> None:
        self.send(mavlink2.MAVLink_hil_actuator_controls_message(0, [c] * 4 + [0.0] * 12, 128, 0))

    def drain(self) -> None:
        while True:
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                return
            self.parser.buf = bytearray()
            self.parser.buf_index = 0
            for m in self.parser.parse_buffer(data) or []:
                self._check(m)

    def _check(self, m) -> None:
        t = m.get_type()
        self.seen[t] += 1
        if t == "ATTITUDE":
            vals = (m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed)
            if not all(math.isfinite(v) for v in vals):
                self.bad_values.append(f"ATTITUDE {vals}")
        elif t == "ACTUATOR_OUTPUT_STATUS":
            vals = list(m.actuator[:4])
            self.outputs.append(vals)
            if not all(v == 900.0 or 1000.0 <= v <= 2000.0 for v in vals):
                self.bad_values.append(f"ACTUATOR_OUTPUT_STATUS {vals}")
        elif t == "COMMAND_ACK":
            self.acks.append((m.command, m.result))

    def close(self) -> None:
        self.sock.close()


def _send_paced(sock: socket.socket, addr, frames, rate: float, each=None) -> Counter:
    """Send the datagrams at ``rate`` per second; call ``each()`` about every 10 ms (the pilot's tick)."""
    sent = Counter()
    t0 = time.monotonic()
    next_each = t0
    for i, (cat, data) in enumerate(frames):
        target = t0 + i / rate
        now = time.monotonic()
        if target > now:
            time.sleep(target - now)
        try:
            sock.sendto(data, addr)
            sent[cat] += 1
        except OSError as exc:  # e.g. EMSGSIZE for the oversized category
            sent[f"unsendable:{exc.errno}"] += 1
        if each is not None and time.monotonic() >= next_each:
            each()
            next_each = time.monotonic() + 0.01
    return sent


def test_plant_survives_hostile_frames_and_never_acts_on_an_invalid_value():
    with sitl(initial="hover", altitude=50, command_timeout=0.5) as plant:
        pilot = Pilot(plant.port)
        fuzz = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            pilot.arm()
            for _ in range(20):
                pilot.hover()
                time.sleep(0.01)
                pilot.drain()
            assert (400, 0) in pilot.acks, pilot.acks

            def tick():
                pilot.hover()
                pilot.drain()

            t0 = time.monotonic()
            sent = _send_paced(fuzz, ("127.0.0.1", plant.port), hostile_frames(N_FRAMES, seed=21), SEND_RATE, tick)
            fuzz_s = time.monotonic() - t0
            # still alive and still obeying a valid client afterwards
            # (the plant may still be working through the flood's backlog in its socket buffer on a loaded
            # machine: the arm is asked again every 0.5 s for 5 s; a deaf or hung plant answers none of them)
            pilot.acks.clear()
            t_end = time.monotonic() + 5.0
            next_arm = 0.0
            while time.monotonic() < t_end and (400, 0) not in pilot.acks:
                if time.monotonic() >= next_arm:
                    pilot.arm()
                    next_arm = time.monotonic() + 0.5
                tick()
                time.sleep(0.01)
            assert plant.proc.poll() is None, "the plant died"
            assert (400, 0) in pilot.acks, "no COMMAND_ACK after the fuzzing: hung or deaf"
            att_before = pilot.seen["ATTITUDE"]
            for _ in range(30):
                tick()
                time.sleep(0.01)
            assert pilot.seen["ATTITUDE"] > att_before, "telemetry stopped"
        finally:
            pilot.close()
            fuzz.close()
    stats = plant.stats()
    print(f"\nplant: {sum(sent.values())} hostile datagrams in {fuzz_s:.1f} s, by category {dict(sent)}")
    print(f"plant counters: {stats}")
    print(f"pilot saw {dict(pilot.seen)}")
    assert not pilot.bad_values, pilot.bad_values[:5]
    # (a 3 kHz flood overflows the plant's socket buffer when the shared machine stalls it: the kernel drops)
    assert stats["datagrams"] >= 0.5 * N_FRAMES
    assert stats["bad_frames"] > N_FRAMES // 5
    assert stats["bad_motor_commands"] > 0  # NaN / out-of-range motor commands were refused and counted
    assert pilot.seen["ACTUATOR_OUTPUT_STATUS"] > 0


@pytest.mark.parametrize(
    "values",
    [
        pytest.param([math.nan] * 4, id="nan"),
        pytest.param([math.inf, C_HOVER, C_HOVER, C_HOVER], id="inf"),
        pytest.param([5.0] * 4, id="five"),
        pytest.param([-3.0, C_HOVER, C_HOVER, C_HOVER], id="negative"),
        pytest.param([1.5] * 4, id="one_and_a_half"),
    ],
)
def test_plant_refuses_an_invalid_motor_command(values):
    """c must be in [0, 1]: a command outside it is invalid and must not move the motors (not even clamped).
    Regression: the plant used to clamp [5, 5, 5, 5] to full throttle (found here, fixed in mavlink_face)."""
    with sitl(initial="hover", altitude=50, command_timeout=0.5) as plant:
        pilot = Pilot(plant.port)
        try:
            pilot.arm()
            for _ in range(30):
                pilot.hover()
                time.sleep(0.01)
                pilot.drain()
            pilot.outputs.clear()
            for _ in range(20):
                pilot.send(mavlink2.MAVLink_hil_actuator_controls_message(0, values + [0.0] * 12, 128, 0))
                time.sleep(0.01)
                pilot.drain()
            time.sleep(0.1)
            pilot.drain()
        finally:
            pilot.close()
    hover_us = hover_pwm_us()
    assert pilot.outputs, "no ACTUATOR_OUTPUT_STATUS"
    for out in pilot.outputs:
        np.testing.assert_allclose(out, [hover_us] * 4, atol=1.0)


# ----------------------------------------------------------------------------------------------- controller


class SpoofedUdp:
    """Sends UDP datagrams with a forged source address (raw socket, IP_HDRINCL; needs root): the attacker
    on a shared network who pretends to be the vehicle. UDP checksum 0 (none) is legal on IPv4."""

    def __init__(self, src: tuple[str, int]):
        self.src = src
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)
        self.sock.setsockopt(socket.IPPROTO_IP, socket.IP_HDRINCL, 1)

    def sendto(self, data: bytes, dst: tuple[str, int]) -> None:
        udp = struct.pack("!HHHH", self.src[1], dst[1], 8 + len(data), 0)
        # version/IHL, TOS, total length, id, flags/fragment, TTL, protocol, checksum (kernel fills), src, dst
        ip = struct.pack("!BBHHHBBH4s4s", 0x45, 0, 20 + len(udp) + len(data), 0, 0, 64, socket.IPPROTO_UDP, 0,
                         socket.inet_aton(self.src[0]), socket.inet_aton(dst[0]))
        self.sock.sendto(ip + udp + data, (dst[0], 0))

    def close(self) -> None:
        self.sock.close()


@pytest.fixture(scope="module")
def fuzzed_controller_flight(tmp_path_factory):
    """One flight: the SITL pushes to a listening controller (udpin). Phase 1 fuzzes the controller's port
    from another address; phase 2 forges the SITL's own source address (raw socket) so the hostile frames
    get past the adapter's peer lock into the decoder and the core."""
    log = tmp_path_factory.mktemp("fuzz") / "fuzzed.mcap"
    cport = free_udp_port()
    duration = 2 * N_FRAMES / SEND_RATE + 5.0
    fuzz = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    fuzz.bind(("127.0.0.1", 0))
    fuzz.setblocking(False)
    got_from_controller = Counter()

    def drain_fuzz_socket():
        while True:
            try:
                data = fuzz.recv(65535)
            except BlockingIOError:
                return
            got_from_controller["datagrams"] += 1
            got_from_controller["bytes"] += len(data)

    spoofed = sent_spoofed = None
    try:
        with (
            sitl(initial="hover", altitude=50, listen=f"udpout:127.0.0.1:{cport}") as plant,
            controller(f"udpin:127.0.0.1:{cport}", log, "--duration", str(duration)) as ctl,
        ):
            assert wait_for_line(ctl.stderr_path, "control started", 60), ctl.stderr_path.read_text()[-3000:]
            time.sleep(1.0)
            t0 = time.monotonic()
            frames = hostile_frames(N_FRAMES, seed=22, trusted=(1, 1), foreign=(66, 66))
            sent = _send_paced(fuzz, ("127.0.0.1", cport), frames, SEND_RATE, drain_fuzz_socket)
            try:
                spoofed = SpoofedUdp(("127.0.0.1", plant.port))
            except PermissionError:
                spoofed = None
            if spoofed is not None:
                frames = hostile_frames(N_FRAMES, seed=23, trusted=(1, 1), foreign=(66, 66))
                sent_spoofed = _send_paced(spoofed, ("127.0.0.1", cport), frames, SEND_RATE, drain_fuzz_socket)
            fuzz_s = time.monotonic() - t0
            rc = ctl.wait(timeout_s=duration + 60)
            drain_fuzz_socket()
    finally:
        fuzz.close()
        if spoofed is not None:
            spoofed.close()
    flight = read_flight(log)
    result = {"rc": rc, "log": log, "stderr": ctl.stderr, "stdout": ctl.stdout, "sent": sent,
              "sent_spoofed": sent_spoofed, "fuzz_s": fuzz_s, "flight": flight, "plant": plant.stats(),
              "got_from_controller": got_from_controller}
    last = flight.link_status[-1] if flight.link_status else {}
    print(f"\ncontroller: {sum(sent.values())} hostile datagrams from another address + "
          f"{sum(sent_spoofed.values()) if sent_spoofed else 'no (no raw socket)'} with the vehicle's forged source "
          f"address, in {fuzz_s:.1f} s; rc {rc}")
    print("controller rejections (last /link/status): "
          + str({k: v for k, v in last.items() if k.startswith(("rx_", "core_"))}))
    print(f"controller modes: {[(round(t, 3), m, why) for t, _, m, why in flight.modes]}")
    print(f"plant counters {result['plant']}; datagrams the controller sent to the fuzzer: {dict(got_from_controller)}")
    return result


def test_controller_neither_crashes_nor_hangs_and_counts_rejections(fuzzed_controller_flight):
    r = fuzzed_controller_flight
    f = r["flight"]
    # (a flood on a loaded machine may starve ATTITUDE past the failsafe timeout: then the run says so, exit 6)
    assert r["rc"] == run_exit_code_for(r["log"]), r["stderr"][-3000:]
    assert "stopped by duration" in r["stdout"]
    assert not f.truncated
    last = f.link_status[-1]
    assert last["rx_foreign_source"] >= 0.9 * N_FRAMES  # phase 1: dropped by the peer lock, counted
    if r["sent_spoofed"] is None:
        pytest.skip("no raw socket (not root): the forged-source phase did not run")
    assert last["rx_bad_data"] > N_FRAMES // 5  # phase 2: CRC, length, garbage ... rejected by the decoder
    assert last["rx_nonfinite"] > 0 and last["rx_implausible"] > 0
    assert last["core_foreign_frames"] > 0  # frames from 66/66 on the vehicle's address were ignored


def test_no_invalid_value_reaches_a_motor_command_or_the_controller_state(fuzzed_controller_flight):
    f = fuzzed_controller_flight["flight"]
    assert len(f.motor_cmd) > 100
    assert np.all(np.isfinite(f.motor_cmd)) and np.all((f.motor_cmd >= 0) & (f.motor_cmd <= 1))
    assert np.all(np.isfinite(f.rates))
    assert np.all(np.abs(f.rates) <= 35.0), np.max(np.abs(f.rates))  # nothing impossible was believed


def test_fuzz_datagrams_do_not_redirect_the_controllers_commands(fuzzed_controller_flight):
    """Regression (found here): udpin used to adopt the source of any datagram as its peer."""
    r = fuzzed_controller_flight
    assert r["got_from_controller"]["datagrams"] == 0, dict(r["got_from_controller"])


def test_the_vehicle_keeps_getting_commands_during_the_flood(fuzzed_controller_flight):
    """At CI scale (3,000 + 3,000 datagrams at 3 kHz) the loop keeps up. The 100,000 run does not: see
    docs/safety.md (decoding a sustained forged-source flood costs more CPU than a 2-core machine has)."""
    r = fuzzed_controller_flight
    assert r["plant"].get("command_timeouts", 0) == 0, r["plant"]
