"""Signing and who-may-command, end to end over UDP against a live vtol-sitl (and the controller).

With ``--signing-key`` the plant refuses unsigned, wrongly signed, replayed and stale commands (arm, motor
commands), signs its own telemetry, and never shows the key; with ``--allow`` only the listed senders are
obeyed. The controller with ``--signing-key`` flies a signed plant and refuses unsigned telemetry.
"""

from __future__ import annotations

import os
import socket
import time

import pytest
from proc_helpers import hover_pwm_us
from test_hardening_harness import sitl

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink2

from vtol_companion.security import SignatureVerifier, SigningKey, install_signing, signing_timestamp_10us

pytestmark = [pytest.mark.realtime, pytest.mark.e2e]

KEY = bytes(range(100, 132))
WRONG = bytes(range(1, 33))
C_HOVER = 408.85059229281035 / 580.0
HOVER_US = hover_pwm_us()


@pytest.fixture
def key_file(tmp_path):
    p = tmp_path / "vehicle.key"
    p.write_bytes(KEY)
    p.chmod(0o600)
    return p


class Client:
    """A ground-station-like client (sysid/compid of choice), optionally signing with a key."""

    def __init__(self, port: int, sysid: int = 255, compid: int = 190, key: bytes | None = None, link_id: int = 1):
        self.addr = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)  # 250 Hz telemetry while idle
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        if key is not None:
            install_signing(self.mav, SigningKey(key), allowed_unsigned_msg_ids=(), link_id=link_id)
        self.parser = mavlink2.MAVLink(None)  # reads the plant's frames without checking signatures
        self.parser.robust_parsing = True
        self.raw: list[bytes] = []
        self.acks: list[tuple[int, int]] = []
        self.outputs: list[list[float]] = []
        self.armed_seen: list[bool] = []

    def send(self, msg) -> bytes:
        buf = bytes(msg.pack(self.mav))
        self.sock.sendto(buf, self.addr)
        return buf

    def heartbeat(self) -> bytes:
        return self.send(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))

    def arm(self, value: float = 1.0) -> bytes:
        self.drain()  # a full receive buffer would drop the COMMAND_ACK
        return self.send(mavlink2.MAVLink_command_long_message(1, 1, 400, 0, value, 0, 0, 0, 0, 0, 0))

    def motors(self, c: float) -> bytes:
        return self.send(mavlink2.MAVLink_hil_actuator_controls_message(0, [c] * 4 + [0.0] * 12, 128, 0))

    def pump(self, seconds: float, each=None) -> None:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            if each is not None:
                each()
            time.sleep(0.01)
            self.drain()

    def drain(self) -> None:
        while True:
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                return
            self.raw.append(data)
            self.parser.buf = bytearray()
            self.parser.buf_index = 0
            for m in self.parser.parse_buffer(data) or []:
                t = m.get_type()
                if t == "COMMAND_ACK":
                    self.acks.append((m.command, m.result))
                elif t == "ACTUATOR_OUTPUT_STATUS":
                    self.outputs.append(list(m.actuator[:4]))
                elif t == "HEARTBEAT":
                    self.armed_seen.append(bool(m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED))

    def close(self) -> None:
        self.sock.close()


def _frames(datagrams: list[bytes]) -> list[bytes]:
    """Split datagrams into frames (MAVLink 2 only) by their length fields."""
    out = []
    for d in datagrams:
        i = 0
        while i + 12 <= len(d) and d[i] == 0xFD:
            n = 12 + d[i + 1] + (13 if d[i + 2] & 1 else 0)
            out.append(d[i : i + n])
            i += n
    return out


def test_signed_plant_refuses_unsigned_wrong_replayed_and_stale_commands(key_file):
    with sitl(initial="hover", altitude=50, command_timeout=0.5, signing_key=str(key_file)) as plant:
        unsigned = Client(plant.port, key=None)
        wrong = Client(plant.port, key=WRONG, link_id=2)
        good = Client(plant.port, key=KEY, link_id=3)
        clients = (unsigned, wrong, good)
        try:
            for c in clients:
                c.heartbeat()  # HEARTBEAT is accepted unsigned (PX4's rule): each becomes a telemetry client
            # 1. unsigned and wrongly signed arm commands: no ACK, still disarmed
            for c in (unsigned, wrong):
                c.arm()
                c.pump(0.3)
                assert (400, 0) not in c.acks, c.acks
            unsigned.pump(1.2)  # the next 1 Hz HEARTBEAT
            assert unsigned.armed_seen and not unsigned.armed_seen[-1], "armed by an unsigned command"
            # 2. the right key arms, and drives the motors
            good.arm()
            good.pump(0.3, each=lambda: good.motors(C_HOVER))
            assert (400, 0) in good.acks, good.acks
            fast = good.motors(0.9)  # a signed full-ish throttle frame, captured for the replay below
            good.pump(0.15)
            good.pump(0.3, each=lambda: good.motors(C_HOVER))
            # 3. unsigned and wrongly signed motor commands, the replayed frame, and a frame from a new
            #    stream stamped two minutes ago: none may move the motors off hover
            stale_signer = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
            install_signing(stale_signer, SigningKey(KEY), allowed_unsigned_msg_ids=(), link_id=9,
                            now_10us=lambda: signing_timestamp_10us(time.time() - 120))
            stale = bytes(mavlink2.MAVLink_hil_actuator_controls_message(0, [0.9] * 4 + [0.0] * 12, 128, 0)
                          .pack(stale_signer))
            good.outputs.clear()

            def attacks():
                good.motors(C_HOVER)  # the genuine stream goes on
                unsigned.motors(0.95)
                wrong.motors(0.95)
                good.sock.sendto(fast, good.addr)  # replay, from the genuine client's own address
                good.sock.sendto(stale, good.addr)

            good.pump(0.6, each=attacks)
            assert good.outputs, "no ACTUATOR_OUTPUT_STATUS"
            assert all(abs(v - HOVER_US) < 1.0 for out in good.outputs for v in out), good.outputs[-3:]
            # 4. the plant's own frames are signed with the key
            telemetry = _frames(good.raw)
            assert telemetry and all(f[2] & 0x01 for f in telemetry)
            v = SignatureVerifier(SigningKey(KEY))
            assert all(v.check(f) in ("ok", "replayed") for f in telemetry)  # (one frame per datagram copy)
            assert v.counters["ok"] > 10
        finally:
            for c in clients:
                c.close()
    stats = plant.stats()
    text = plant.ready_line + plant.stderr_path.read_text(errors="replace")
    print(f"\nsigned plant counters: {stats}")
    assert stats["signature_rejected"] >= 6
    assert stats["bad_signature"] >= 2 and stats["replayed"] >= 2 and stats["stale"] >= 2
    assert stats["signed_ok"] > 10
    assert KEY.hex() not in text and repr(KEY) not in text  # only the fingerprint is ever shown
    assert SigningKey(KEY).fingerprint_short in text


def test_allow_list_only_the_listed_sender_commands(tmp_path):
    with sitl(initial="hover", altitude=50, command_timeout=0.5, allow="255:190") as plant:
        stranger = Client(plant.port, sysid=66, compid=66)
        owner = Client(plant.port, sysid=255, compid=190)
        try:
            stranger.heartbeat()
            stranger.arm()
            stranger.pump(0.4)
            assert not stranger.acks, "a stranger's command was answered"
            owner.arm()
            owner.pump(0.3, each=lambda: owner.motors(C_HOVER))
            assert (400, 0) in owner.acks
            owner.outputs.clear()
            owner.pump(0.5, each=lambda: (owner.motors(C_HOVER), stranger.motors(1.0), stranger.arm(0.0)))
            assert owner.outputs and all(abs(v - HOVER_US) < 1.0 for out in owner.outputs for v in out)
            assert stranger.outputs, "the stranger still receives telemetry (may watch, not command)"
        finally:
            stranger.close()
            owner.close()
    stats = plant.stats()
    print(f"\nallow-list plant counters: {stats}")
    assert stats["not_allowed"] >= 20


def test_unreadable_or_bad_key_is_one_clear_error(tmp_path):
    import subprocess
    import sys

    bad = tmp_path / "short.key"
    bad.write_bytes(b"123")
    bad.chmod(0o600)
    for arg, needle in ((str(bad), "found 3 bytes"), (str(tmp_path / "missing.key"), "does not exist")):
        r = subprocess.run([sys.executable, "-m", "sitl_plant", "--listen", "udpin:127.0.0.1:0", "--signing-key", arg],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("vtol-sitl: error: signing key") and needle in lines[0], lines
    r = subprocess.run([sys.executable, "-m", "sitl_plant", "--listen", "udpin:127.0.0.1:0", "--allow", "1:x"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "allow list" in r.stderr and r.stderr.count("\n") == 1


# ------------------------------------------------------------------------------------------------ controller


def _short_timeouts(tmp_path) -> str:
    cfg = tmp_path / "fast.toml"
    cfg.write_text("[link]\nconnect_timeout_s = 2.0\ncommand_timeout_s = 0.3\n")
    return str(cfg)


def test_signed_controller_flies_a_signed_plant_and_never_logs_the_key(tmp_path, key_file):
    from proc_helpers import run_exit_code_for
    from test_hardening_harness import controller, read_flight

    from vtol_companion.recorder import open_log

    log = tmp_path / "signed.mcap"
    with sitl(initial="hover", altitude=20, signing_key=str(key_file)) as plant, controller(
        f"udpout:127.0.0.1:{plant.port}", log, "--signing-key", str(key_file), "--duration", "2"
    ) as ctl:
        rc = ctl.wait(timeout_s=90)
    assert rc == run_exit_code_for(log), ctl.stderr[-2000:]
    flight = read_flight(log)
    assert len(flight.t_s) > 200 and "mpc" in flight.tick_modes
    status = flight.link_status[-1]
    assert status["signing_signed_ok"] > 200 and status["rx_signature_rejected"] == 0
    assert plant.stats()["signature_rejected"] == 0 and plant.stats()["signed_ok"] > 200
    blob = log.read_bytes() + (ctl.stdout + ctl.stderr).encode()
    assert KEY not in blob and KEY.hex().encode() not in blob and KEY.hex().upper().encode() not in blob
    meta = open_log(log).metadata["vtol_companion.run"]
    assert meta["signing_key_fingerprint_sha256"] == SigningKey(KEY).fingerprint
    print(f"\nsigned flight: {len(flight.t_s)} ticks, controller signing counters "
          f"{ {k: v for k, v in status.items() if 'sign' in k} }")


def test_signed_controller_ignores_an_unsigned_vehicle(tmp_path, key_file):
    from test_hardening_harness import controller

    with sitl(initial="hover", altitude=20) as plant, controller(
        f"udpout:127.0.0.1:{plant.port}", tmp_path / "x.mcap", "--signing-key", str(key_file), "--no-record",
        "--config", _short_timeouts(tmp_path), "--duration", "2"
    ) as ctl:
        rc = ctl.wait(timeout_s=90)
    errors = [ln for ln in ctl.stderr.splitlines() if "error" in ln]
    assert rc == 2 and len(errors) == 1 and "no HEARTBEAT from an autopilot" in errors[0], ctl.stderr[-2000:]
    assert plant.stats()["motor_commands"] == 0 and plant.stats()["commands_long"] == 0


def test_unsigned_controller_cannot_arm_a_signed_plant(tmp_path, key_file):
    from test_hardening_harness import controller

    with sitl(initial="hover", altitude=20, signing_key=str(key_file)) as plant, controller(
        f"udpout:127.0.0.1:{plant.port}", tmp_path / "x.mcap", "--no-record", "--config", _short_timeouts(tmp_path),
        "--duration", "2"
    ) as ctl:
        rc = ctl.wait(timeout_s=90)
    assert rc == 2 and "arming refused" in ctl.stderr, ctl.stderr[-2000:]
    stats = plant.stats()
    assert stats["signature_rejected"] >= 3 and stats["commands_long"] == 0 and stats["motor_commands"] == 0
