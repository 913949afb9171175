"""The viewer's server answers only Host: 127.0.0.1 / localhost, and dies with its parent."""

from __future__ import annotations

import http.client
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from evtele.viz._server import MeshcatServer, host_allowed

pytestmark = pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs Linux /proc")

ROOT = Path(__file__).resolve().parents[1]


def _get(port: int, host: str | None, path: str = "/static/", headers=()) -> int:
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        c.putrequest("GET", path, skip_host=True)
        if host is not None:
            c.putheader("Host", host)
        for k, v in headers:
            c.putheader(k, v)
        c.endheaders()
        r = c.getresponse()
        r.read()
        return r.status
    finally:
        c.close()


def test_host_allowed_names() -> None:
    for ok in ("127.0.0.1", "127.0.0.1:7000", "localhost", "LOCALHOST:80", "localhost:7001"):
        assert host_allowed(ok), ok
    for bad in (
        None,
        "",
        "evil.example",
        "evil.example:7000",
        "127.0.0.1.evil.example",
        "localhost.evil.example:7000",
        "10.0.0.1:7000",
        "[::1]:7000",
        "0.0.0.0:7000",
    ):
        assert not host_allowed(bad), bad


def test_server_refuses_foreign_host_headers() -> None:
    with MeshcatServer() as server:
        port = int(server.web_url.rsplit(":", 1)[1].split("/")[0])
        assert _get(port, f"127.0.0.1:{port}") == 200
        assert _get(port, f"localhost:{port}") == 200
        # a DNS-rebinding page: the browser sends the attacker's name
        assert _get(port, f"rebind.evil.example:{port}") == 403
        assert _get(port, "127.0.0.1.evil.example") == 403
        ws = (
            ("Upgrade", "websocket"),
            ("Connection", "Upgrade"),
            ("Sec-WebSocket-Key", "dGhlIHNhbXBsZSBub25jZQ=="),
            ("Sec-WebSocket-Version", "13"),
        )
        assert _get(port, f"rebind.evil.example:{port}", "/", ws) == 403
        assert _get(port, f"127.0.0.1:{port}", "/", ws) == 101


_PARENT = """
import sys, time
from evtele.viz._server import MeshcatServer
s = MeshcatServer()
print(s.pid, s.web_url, flush=True)
time.sleep(600)
"""


def _gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return True
    return "\nState:\tZ" in state  # exited, waiting to be reaped by init


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(1.0)
        return s.connect_ex(("127.0.0.1", port)) == 0


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_server_ends_when_its_parent_is_killed(sig: signal.Signals) -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    parent = subprocess.Popen(
        [sys.executable, "-c", _PARENT], stdout=subprocess.PIPE, text=True, env=env
    )
    pid = None
    try:
        line = parent.stdout.readline()  # type: ignore[union-attr]
        pid_s, url = line.split()
        pid, port = int(pid_s), int(url.rsplit(":", 1)[1].split("/")[0])
        assert not _gone(pid) and _listening(port)
        parent.send_signal(sig)  # SIGKILL: no atexit, no __del__, no close()
        parent.wait(timeout=10)
        deadline = time.monotonic() + 10.0
        while not _gone(pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _gone(pid), f"meshcat server {pid} outlived its parent"
        # the thread that saw the parent go exits the whole group, and the main thread can
        # show as a zombie while the others still hold the sockets: wait for the port too
        while _listening(port) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _listening(port), f"port {port} still served after the server exited"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        if pid is not None and not _gone(pid):  # the test failed: leave nothing behind
            os.kill(pid, signal.SIGKILL)
