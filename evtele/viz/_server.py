"""A meshcat server that listens on 127.0.0.1 only.

meshcat's own server (``meshcat.Visualizer()`` with no ``zmq_url``, or the
``meshcat-server`` command) binds its ZMQ socket to ``127.0.0.1`` but starts
the tornado HTTP/websocket server with ``app.listen(port)``, which listens on
*every* interface (meshcat-python issue #14 is still open). evtele therefore
runs meshcat's :class:`~meshcat.servers.zmqserver.ZMQWebSocketBridge` in a
child process of its own, with the HTTP server's ``listen`` pinned to
``127.0.0.1``, and connects a :class:`meshcat.Visualizer` to it by ``zmq_url``.

Two more defences:

- **Host header.** The HTTP and websocket server answers only requests whose
  ``Host`` header names ``127.0.0.1`` or ``localhost`` (any port); any other
  gets 403. A web page the user visits cannot reach the viewer through a DNS
  name that it rebinds to 127.0.0.1 (DNS rebinding).
- **Parent watchdog.** The server ends when the process that started it ends,
  however it ends (SIGKILL included, when no ``close`` or ``atexit`` runs): a
  thread in the server checks every 0.2 s that its parent is still its
  parent, and exits otherwise.

Run as ``python -m evtele.viz._server [--parent-pid PID]``; it prints
``zmq_url=...`` and ``web_url=...`` lines, like meshcat's server does, then
serves until killed or until process PID ends.
"""

from __future__ import annotations

import contextlib
import io
import os
import queue
import signal
import subprocess
import sys
import threading
import warnings
from typing import TYPE_CHECKING

from evtele.errors import EvteleError

if TYPE_CHECKING:  # pragma: no cover
    import meshcat

__all__ = ["LOCALHOST", "ALLOWED_HOSTS", "MeshcatServer", "MeshcatServerError", "host_allowed"]

#: The only address the viewer's sockets bind to.
LOCALHOST = "127.0.0.1"
#: Host header names the viewer's HTTP server answers.
ALLOWED_HOSTS = frozenset({"127.0.0.1", "localhost"})
PARENT_POLL_S = 0.2


def host_allowed(host: str | None) -> bool:
    """Whether a ``Host`` header value (``name`` or ``name:port``) names this machine."""
    if not host:
        return False
    name, sep, port = host.strip().rpartition(":")
    if not sep or not port.isdigit():
        name = host.strip()
    return name.lower() in ALLOWED_HOSTS


class MeshcatServerError(EvteleError):
    """The local meshcat server could not be started or did not answer."""


class MeshcatServer:
    """A localhost-only meshcat server in a child process, and a client for it.

    ``visualizer`` is a :class:`meshcat.Visualizer` connected to the server;
    ``web_url`` is the page to open (``http://127.0.0.1:<port>/static/``).
    Use as a context manager, or call :meth:`close`; the child is also killed
    when the Python process exits.
    """

    def __init__(self, *, start_timeout_s: float = 20.0) -> None:
        env = dict(os.environ)
        # the child must import this same evtele, even when it is not installed
        pkg_root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env["PYTHONPATH"] = os.pathsep.join(p for p in (pkg_root, env.get("PYTHONPATH", "")) if p)
        self._proc: subprocess.Popen[bytes] | None = subprocess.Popen(
            [sys.executable, "-u", "-m", "evtele.viz._server", "--parent-pid", str(os.getpid())],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            stdin=subprocess.DEVNULL,
            env=env,
            start_new_session=True,
        )
        lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=_pump, args=(self._proc.stdout, lines), daemon=True).start()
        urls: dict[str, str] = {}
        try:
            while len(urls) < 2:
                line = lines.get(timeout=start_timeout_s)
                if line == "":
                    raise MeshcatServerError(
                        f"the meshcat server exited (code {self._proc.poll()}) before it "
                        f"printed its URLs; run 'python -m evtele.viz._server' to see why"
                    )
                key, _, value = line.partition("=")
                if key in ("zmq_url", "web_url"):
                    urls[key] = value
        except queue.Empty as err:
            self.close()
            raise MeshcatServerError(
                f"the meshcat server did not start within {start_timeout_s} s"
            ) from err
        except MeshcatServerError:
            self.close()
            raise
        self.zmq_url = urls["zmq_url"]
        self.web_url = urls["web_url"]
        self.pid = self._proc.pid
        with warnings.catch_warnings():
            # meshcat 0.3.2 imports zmq.eventloop.ioloop, deprecated since pyzmq 17
            warnings.filterwarnings("ignore", "zmq.eventloop.ioloop", DeprecationWarning)
            import meshcat

        # meshcat's client prints the URL on connect; a library should not print
        with contextlib.redirect_stdout(io.StringIO()):
            self.visualizer: meshcat.Visualizer = meshcat.Visualizer(zmq_url=self.zmq_url)

    def close(self) -> None:
        """Stop the server process (idempotent)."""
        proc, self._proc = self._proc, None
        if proc is None or proc.poll() is not None:
            return
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)

    def __enter__(self) -> MeshcatServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # a best effort; close() is the contract
        with contextlib.suppress(Exception):
            self.close()


def _pump(stream: io.BufferedReader | None, out: queue.Queue[str]) -> None:
    if stream is None:
        out.put("")
        return
    for raw in stream:
        out.put(raw.decode("utf-8", "replace").strip())
    out.put("")  # EOF: the child exited


def _watch_parent(parent_pid: int) -> None:  # pragma: no cover - runs in the child
    """Exit the process as soon as ``parent_pid`` is no longer its parent."""
    import time

    while os.getppid() == parent_pid:
        time.sleep(PARENT_POLL_S)
    os._exit(0)  # the parent is gone: no clean-up can be owed to it


def _serve(argv: list[str] | None = None) -> None:  # pragma: no cover - runs in the child
    import argparse
    import functools

    import tornado.web
    from meshcat.servers.zmqserver import ZMQWebSocketBridge

    ap = argparse.ArgumentParser(prog="python -m evtele.viz._server")
    ap.add_argument("--parent-pid", type=int, help="exit when this process ends")
    args = ap.parse_args(argv)
    if args.parent_pid is not None:
        if os.getppid() != args.parent_pid:  # already gone before we started
            sys.exit(0)
        threading.Thread(target=_watch_parent, args=(args.parent_pid,), daemon=True).start()

    class LocalhostBridge(ZMQWebSocketBridge):
        def make_app(self):  # type: ignore[no-untyped-def]
            app = super().make_app()
            # tornado's default address "" means all interfaces
            app.listen = functools.partial(app.listen, address=LOCALHOST)
            find = app.find_handler

            def find_handler(request, **kwargs):  # type: ignore[no-untyped-def]
                if not host_allowed(request.headers.get("Host")):  # none: HTTP/1.0, refused
                    return app.get_handler_delegate(
                        request, tornado.web.ErrorHandler, {"status_code": 403}
                    )
                return find(request, **kwargs)

            app.find_handler = find_handler
            return app

    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    bridge = LocalhostBridge(host=LOCALHOST)
    print(f"zmq_url={bridge.zmq_url}", flush=True)
    print(f"web_url={bridge.web_url}", flush=True)
    bridge.run()


if __name__ == "__main__":  # pragma: no cover
    _serve()
