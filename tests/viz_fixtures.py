"""Synthetic episode folders and browser helpers for the viz tests.

``write_synthetic_episode`` rolls a robot's own dynamics out under a PD law
with gravity compensation, adds estimation noise to get ``x_hat``, runs an
open-loop predictor with a model bias to get ``x_check`` (reset to ``x_hat``
whenever a mean-distance trigger fires), and makes a few policy decisions. The
numbers are plausible, not a simulation of the paper: they exercise the
folder format of docs/CONTRACTS.md until the real simulator writes episodes.
"""

from __future__ import annotations

import base64
import contextlib
import functools
import http.server
import json
import os
import re
import shutil
import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from evtele.robot import load_robot

__all__ = [
    "write_synthetic_episode",
    "serve_directory",
    "find_chromium",
    "chromium_screenshot",
    "CHROMIUM_FLAGS",
    "decode_static_html",
    "external_references",
    "colour_counts",
    "shows_arm_scene",
    "listening_addresses",
    "arm_episode_dir",
    "arm_replay_html",
    "OUT_DIR",
]

#: start and goal of the paper's reaching task (Sec. IV) for the two-link arm
ARM_Q0 = np.array([0.0, np.pi])
ARM_QGOAL = np.array([np.pi / 2, 0.0])


def write_synthetic_episode(
    out_dir: str | Path,
    robot_name: str = "two_link_arm",
    *,
    n_steps: int = 2000,
    replan_every: int = 100,
    seed: int = 0,
    delta_est: float = 10.0,
    delta_ctrl: float = 1e-6,
) -> Path:
    """Write ``out_dir/episode.npz`` and ``out_dir/summary.json``; return ``out_dir``."""
    rng = np.random.default_rng(seed)
    robot = load_robot(robot_name)
    nq, nx = robot.nq, robot.nx
    if robot_name == "two_link_arm":
        q0, q_goal = ARM_Q0.copy(), ARM_QGOAL.copy()
    else:
        q0 = np.asarray(robot.neutral_state()[:nq])
        q_goal = q0 + np.linspace(0.6, -0.4, nq)
    x_goal = np.concatenate([q_goal, np.zeros(nq)])
    K, ts = n_steps, robot.ts_s
    # a slow PD reach that takes most of the episode, as in the paper
    M = robot.mass_matrix(q0)
    kp = 0.5 * np.diag(M).clip(0.05)
    kd = 1.5 * np.diag(M).clip(0.05)
    x_true = np.empty((K + 1, nx))
    x_hat = np.empty((K, nx))
    x_check = np.empty((K, nx))
    u = np.empty((K, nq))
    gamma_est = np.zeros(K, dtype=np.int8)
    d_est_trigger = np.empty(K)
    d_est = np.empty(K)
    x = np.concatenate([q0, np.zeros(nq)])
    x_true[0] = x
    xc = x.copy()
    noisy = (np.arange(K) * ts >= 6.0) & (np.arange(K) * ts < 12.0)
    # scale so that the mean-distance trigger fires now and then, more when noisy
    scale = delta_est / 0.15**2
    for k in range(K):
        std = 0.01 * (9.0 if noisy[k] else 1.0)
        xh = x + rng.normal(0.0, std, nx) * np.r_[np.ones(nq), 0.3 * np.ones(nq)]
        d_trig = scale * float(np.sum((xh[:nq] - xc[:nq]) ** 2))
        d_est_trigger[k] = d_trig
        if d_trig >= delta_est:
            gamma_est[k] = 1
            xc = xh.copy()
        d_est[k] = scale * float(np.sum((xh[:nq] - xc[:nq]) ** 2))
        x_hat[k] = xh
        x_check[k] = xc
        q, v = x[:nq], x[nq:]
        uk = kp * (q_goal - q) - kd * v + robot.gravity_torque(q)
        u[k] = uk
        w = rng.normal(0.0, 2e-4 * (50.0 if noisy[k] else 1.0), nx)
        x = robot.step(x, uk) + w
        x_true[k + 1] = x
        # the operator's predictor has a small model bias: it drifts off
        xc = robot.step(xc, uk) + np.r_[np.zeros(nq), 0.5 * ts * np.ones(nq)]
    ctrl_steps = np.arange(0, K, replan_every, dtype=np.int64)
    C = len(ctrl_steps)
    d_ctrl_trigger = delta_ctrl * 10.0 ** rng.uniform(-2.0, 1.5, C)
    d_ctrl_trigger[0] = np.inf  # the first policy is always sent
    gamma_ctrl = (d_ctrl_trigger >= delta_ctrl).astype(np.int8)
    d_ctrl = np.where(gamma_ctrl == 1, 0.0, d_ctrl_trigger)
    P = np.broadcast_to(1e-4 * np.eye(nx), (K, nx, nx)).copy()
    arrays = {
        "t": np.arange(K) * ts,
        "x_true": x_true,
        "x_hat": x_hat,
        "P_hat": P,
        "x_check": x_check,
        "P_check": P,
        "u": u,
        "y": x_hat[:, :nq].copy(),
        "gamma_est": gamma_est,
        "d_est_trigger": d_est_trigger,
        "d_est": d_est,
        "ctrl_steps": ctrl_steps,
        "gamma_ctrl": gamma_ctrl,
        "d_ctrl_trigger": d_ctrl_trigger,
        "d_ctrl": d_ctrl,
        "J_exec": rng.uniform(1.0, 2.0, C),
        "bytes_est_msg": gamma_est.astype(np.int64) * 40,
        "bytes_ctrl_msg": gamma_ctrl.astype(np.int64) * 4000,
        "x_goal": x_goal,
        "ts_s": np.asarray(ts),
    }
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "episode.npz", **arrays)
    n_est, n_ctrl = int(gamma_est.sum()), int(gamma_ctrl.sum())
    summary = {
        "R_est": n_est / K,
        "P_est": 1.0 - n_est / K,
        "R_ctrl": n_ctrl / C,
        "P_ctrl": 1.0 - n_ctrl / C,
        "max_d_est": float(d_est.max()),
        "max_d_ctrl": float(d_ctrl.max()),
        "fact1_ok": bool(d_est.max() <= delta_est),
        "fact2_ok": True,
        "final_error": float(np.linalg.norm(x_true[-1] - x_goal)),
        "realized_cost": 1.0,
        "n_est": n_est,
        "n_ctrl": n_ctrl,
        "bytes_est": int(arrays["bytes_est_msg"].sum()),
        "bytes_ctrl": int(arrays["bytes_ctrl_msg"].sum()),
        "wall_time_s": 0.0,
        "delta_est": delta_est,
        "delta_ctrl": delta_ctrl,
        "seed": seed,
        "task": "synthetic",
        "robot": robot_name,
        "versions": {},
        "frames_est": n_est,
        "frames_ctrl": n_ctrl,
        "bus_time_est_s": 0.0,
        "bus_time_ctrl_s": 0.0,
        "bus_load": 0.0,
        "rejected": 0,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return out


# ------------------------------------------------------------------ browser
class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: object) -> None:  # noqa: A002
        pass


@contextlib.contextmanager
def serve_directory(root: str | Path) -> Iterator[str]:
    """Serve ``root`` over HTTP on 127.0.0.1 (ephemeral port); yields the base URL."""
    handler = functools.partial(_QuietHandler, directory=str(root))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)


def find_chromium() -> str | None:
    """Path of a Chromium binary (Debian's ``chromium`` first), or None."""
    env = os.environ.get("EVTELE_CHROMIUM")
    if env:
        return env
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        path = shutil.which(name)
        if path:
            return path
    return None


#: Headless Chromium with WebGL on the SwiftShader software renderer.
CHROMIUM_FLAGS = (
    "--headless=new",
    "--no-sandbox",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
    "--no-first-run",
    "--no-default-browser-check",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-extensions",
    "--hide-scrollbars",
    "--mute-audio",
)


def chromium_screenshot(
    chromium: str,
    url: str,
    png_path: str | Path,
    *,
    profile_dir: str | Path,
    size: tuple[int, int] = (1280, 800),
    virtual_time_budget_ms: int = 8000,
    timeout_s: float = 60.0,
) -> Path:
    """Load ``url`` in headless Chromium and write a screenshot to ``png_path``."""
    png = Path(png_path)
    png.unlink(missing_ok=True)
    cmd = [
        chromium,
        *CHROMIUM_FLAGS,
        f"--user-data-dir={profile_dir}",
        f"--window-size={size[0]},{size[1]}",
        f"--virtual-time-budget={virtual_time_budget_ms}",
        f"--screenshot={png}",
        url,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
    if proc.returncode != 0 or not png.is_file():
        raise RuntimeError(
            f"chromium failed (code {proc.returncode}) for {url}:\n{proc.stderr[-3000:]}"
        )
    return png


# ------------------------------------------------------- static HTML parsing
_FETCH = re.compile(r'fetch\("data:application/octet-binary;base64,([A-Za-z0-9+/=]+)"\)')


def decode_static_html(page: str) -> list[dict]:
    """The meshcat commands embedded in a static page, in page order."""
    import umsgpack

    return [umsgpack.unpackb(base64.b64decode(m)) for m in _FETCH.findall(page)]


_URL = re.compile(r"""(?:https?:)?//[A-Za-z0-9.\-]+(?::\d+)?[^\s"'<>)]*""")
#: XML namespace names: identifiers in the viewer's code, never fetched
_NAMESPACES = ("http://www.w3.org/",)


def external_references(page: str) -> list[str]:
    """``http(s)://`` URLs a page could fetch, other than localhost.

    XML namespace identifiers are not fetched and are ignored; so are
    the base64 command payloads (they are decoded separately).
    """
    text = _FETCH.sub("", page)
    out = []
    for m in re.finditer(r"https?://[^\s\"'<>)\\]+", text):
        url = m.group(0)
        if url.startswith(_NAMESPACES):
            continue
        if re.match(r"https?://(127\.0\.0\.1|localhost)([:/]|$)", url):
            continue
        out.append(url)
    # tags that load by attribute, whatever the scheme
    out += re.findall(r"<(?:script|link|img|iframe)[^>]*\s(?:src|href)\s*=", text, flags=re.I)
    return out


# ---------------------------------------------------------- screenshot check
#: (hue range in degrees, minimum saturation, minimum value) of what the
#: replay of the two-link arm must show: link 1 and link 2 (the URDF's
#: colours), the ghost (LEGEND.ghost over the scene) and the trail
#: (LEGEND.trail). The ranges leave out meshcat's background gradient, which
#: runs from light blue (hue 205, saturation 0.47) to navy (hue 240, value 0.45).
ARM_COLOUR_CLASSES: dict[str, tuple[float, float, float, float]] = {
    "link1_orange": (12.0, 36.0, 0.55, 0.5),
    "link2_blue": (205.0, 224.0, 0.70, 0.55),
    "ghost_violet": (244.0, 285.0, 0.30, 0.5),
    "trail_teal": (168.0, 196.0, 0.45, 0.4),
}
#: pixels per class, after removing 1-pixel lines and edges (axes, grid, text)
MIN_CLASS_PIXELS = 300


def colour_counts(
    png: str | Path,
    reference_png: str | Path,
    classes: dict[str, tuple[float, float, float, float]],
) -> dict[str, int]:
    """Pixels of each colour class that differ from the reference image.

    A pixel counts if it differs from ``reference_png`` (same size: the page
    without the scene), falls in the class's hue range with at least its
    saturation and value > 0.25, and so do its four neighbours -- which drops
    one- and two-pixel lines such as meshcat's axes and grid and anti-aliased
    text.
    """
    from matplotlib.colors import rgb_to_hsv
    from PIL import Image

    a = np.asarray(Image.open(png).convert("RGB"), dtype=float) / 255.0
    b = np.asarray(Image.open(reference_png).convert("RGB"), dtype=float) / 255.0
    if a.shape != b.shape:
        raise ValueError(f"image sizes differ: {a.shape} vs {b.shape}")
    changed = np.abs(a - b).max(-1) > 0.10
    hsv = rgb_to_hsv(a)
    hue, sat, val = hsv[..., 0] * 360.0, hsv[..., 1], hsv[..., 2]
    out = {}
    for name, (h0, h1, s_min, v_min) in classes.items():
        m = changed & (hue >= h0) & (hue <= h1) & (sat >= s_min) & (val >= v_min)
        core = m.copy()
        core[1:, :] &= m[:-1, :]
        core[:-1, :] &= m[1:, :]
        core[:, 1:] &= m[:, :-1]
        core[:, :-1] &= m[:, 1:]
        core[0, :] = core[-1, :] = False
        core[:, 0] = core[:, -1] = False
        out[name] = int(core.sum())
    return out


def shows_arm_scene(png: str | Path, reference_png: str | Path) -> tuple[bool, dict[str, int]]:
    """Whether the screenshot shows link 1, link 2, the ghost and the trail."""
    counts = colour_counts(png, reference_png, ARM_COLOUR_CLASSES)
    return all(c >= MIN_CLASS_PIXELS for c in counts.values()), counts


# ------------------------------------------------------ shared test artifacts
#: where the viz tests leave what a person may want to look at
#: (episode, replay.html, replay.png, plot.png); ignored by git (out/)
OUT_DIR = Path(
    os.environ.get("EVTELE_TEST_OUT", Path(__file__).resolve().parent.parent / "out" / "test_viz")
)


@functools.cache
def arm_episode_dir() -> Path:
    """A 20 s, 2000-step two-link-arm episode folder.

    ``EVTELE_VIZ_EPISODE=<dir>`` plugs in a real episode written by the
    simulator instead of the synthetic one.
    """
    real = os.environ.get("EVTELE_VIZ_EPISODE")
    if real:
        return Path(real)
    return write_synthetic_episode(OUT_DIR / "arm", "two_link_arm", n_steps=2000)


@functools.cache
def arm_replay_html() -> Path:
    """``replay.html`` of :func:`arm_episode_dir`, written once per test session."""
    from evtele.viz import write_replay_html

    return write_replay_html(arm_episode_dir(), OUT_DIR / "arm" / "replay.html")


# ----------------------------------------------------------- socket checks
def listening_addresses(pid: int) -> list[tuple[str, int]]:
    """``(ip, port)`` of the TCP sockets process ``pid`` listens on (Linux /proc)."""
    import socket

    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        m = re.fullmatch(r"socket:\[(\d+)\]", link)
        if m:
            inodes.add(m.group(1))
    out = []
    for family, af in (("tcp", socket.AF_INET), ("tcp6", socket.AF_INET6)):
        path = Path(f"/proc/{pid}/net/{family}")
        if not path.is_file():
            continue
        for line in path.read_text().splitlines()[1:]:
            f = line.split()
            local, state, inode = f[1], f[3], f[9]
            if state != "0A" or inode not in inodes:  # 0A = LISTEN
                continue
            ip_hex, port_hex = local.split(":")
            raw = bytes.fromhex(ip_hex)
            # /proc prints each 32-bit word in host (little-endian) order
            raw = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
            out.append((socket.inet_ntop(af, raw), int(port_hex, 16)))
    return out
