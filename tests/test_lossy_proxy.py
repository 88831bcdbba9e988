"""The lossy-link proxy in tools/ impairs traffic as configured (it is what the link-fault tests rely on)."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

PROXY_ARGV = (sys.executable, "-m", "sitl_plant.lossy_proxy")  # the installed module
CHECKOUT_PROXY = Path(__file__).resolve().parents[1] / "tools" / "lossy_proxy.py"  # the checkout's script


pytestmark = pytest.mark.realtime  # (make test runs these one at a time, after the rest)


@contextmanager
def echo_server():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.05)
    import threading

    stop = threading.Event()

    def serve():
        while not stop.is_set():
            try:
                data, addr = s.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            s.sendto(data, addr)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        yield s.getsockname()[1]
    finally:
        stop.set()
        t.join(1)
        s.close()


@contextmanager
def proxy(target_port: int, *args: str):
    proc = subprocess.Popen(
        [*PROXY_ARGV, "--target", f"127.0.0.1:{target_port}", *args],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("lossy_proxy: listening on"), line
        port = int(line.split()[3].rsplit(":", 1)[1])
        yield proc, port
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _roundtrips(port: int, n: int, timeout_s: float = 0.3) -> list[float]:
    c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    c.settimeout(timeout_s)
    rtts = []
    try:
        for i in range(n):
            t0 = time.monotonic()
            c.sendto(i.to_bytes(4, "little"), ("127.0.0.1", port))
            try:
                data, _ = c.recvfrom(100)
            except TimeoutError:
                continue
            if int.from_bytes(data, "little") == i:
                rtts.append(time.monotonic() - t0)
    finally:
        c.close()
    return rtts


@pytest.mark.timeout(60)
def test_clean_proxy_forwards_everything():
    with echo_server() as port, proxy(port) as (_proc, pport):
        assert len(_roundtrips(pport, 200)) == 200


@pytest.mark.timeout(60)
def test_loss_rate_and_counters_match_configuration():
    with echo_server() as port, proxy(port, "--loss", "0.3", "--only", "up", "--seed", "7") as (proc, pport):
        got = len(_roundtrips(pport, 400, timeout_s=0.05))
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=5)
    stats = json.loads(out.strip().splitlines()[-1])
    assert stats["up"]["received"] == 400
    assert stats["up"]["dropped"] + stats["up"]["forwarded"] == 400
    # 30 % loss on 400 datagrams: binomial std ~9, so 0.2..0.4 is a >4-sigma band.
    assert 0.2 < stats["up"]["dropped"] / 400 < 0.4
    assert got == stats["up"]["forwarded"]


@pytest.mark.timeout(60)
def test_delay_is_applied():
    with echo_server() as port, proxy(port, "--delay-ms", "20") as (_proc, pport):
        rtts = sorted(_roundtrips(pport, 20))
    assert len(rtts) == 20
    assert rtts[len(rtts) // 2] >= 0.039  # 20 ms each way


@pytest.mark.timeout(60)
def test_sigusr1_cuts_and_restores_the_link():
    with echo_server() as port, proxy(port) as (proc, pport):
        assert len(_roundtrips(pport, 10)) == 10
        proc.send_signal(signal.SIGUSR1)
        time.sleep(0.1)
        assert _roundtrips(pport, 10, timeout_s=0.05) == []
        proc.send_signal(signal.SIGUSR1)
        time.sleep(0.1)
        assert len(_roundtrips(pport, 10)) == 10


@pytest.mark.parametrize("argv", [PROXY_ARGV, (sys.executable, str(CHECKOUT_PROXY))], ids=["module", "checkout"])
def test_bad_arguments_exit_2(argv):
    r = subprocess.run([*argv, "--target", "nonsense"], capture_output=True, text=True)
    assert r.returncode == 2
    assert "HOST:PORT" in r.stderr
    r = subprocess.run([*argv, "--target", "127.0.0.1:1", "--loss", "2"], capture_output=True)
    assert r.returncode == 2
