"""Authenticated episodes: the paper's numbers unchanged, keys nowhere, the watchdog, the CLI."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from evtele.cli import main
from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.security.keys import DIRECTIONS, derive_keys, load_key_file, write_key_file
from evtele.security.secoc import TRAILER_BYTES
from evtele.sim.episode import build_setup, run_closed_loop, run_episode
from evtele.sim.task import NoiseWindow, load_task
from evtele.transport.link import LinkSettings

PAPER = SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml"
BYTE_ARRAYS = {"bytes_est_msg", "bytes_ctrl_msg", "msg_bytes"}


@pytest.fixture
def key(tmp_path: Path) -> Path:
    return write_key_file(tmp_path / "pair.key")


@pytest.mark.slow
def test_paper_scenario_with_authentication_keeps_its_numbers(key: Path, tmp_path) -> None:
    """Same seed with and without a key: every array equal but the message sizes."""
    task = load_task(PAPER).with_overrides(
        duration_s=8.0, noise_windows=(NoiseWindow(2.0, 5.0, 50.0, True),)
    )
    plain = run_episode(task, 2)
    signed = run_episode(task, 2, key_file=key, out_dir=tmp_path / "out")
    a, b = plain.arrays, signed.arrays
    for name in a:
        if name not in BYTE_ARRAYS:
            assert _equal(a[name], b[name]), name
    for name in ("R_est", "P_est", "R_ctrl", "P_ctrl", "n_est", "n_ctrl", "fact1_ok"):
        assert plain.summary[name] == signed.summary[name], name
    assert signed.summary["n_est"] > 0 and signed.summary["authenticated"]
    sent = a["bytes_est_msg"] > 0
    assert np.all(b["bytes_est_msg"][sent] == a["bytes_est_msg"][sent] + TRAILER_BYTES)
    assert signed.summary["bytes_ctrl"] == plain.summary["bytes_ctrl"] + TRAILER_BYTES * int(
        plain.summary["n_ctrl"]
    )
    assert signed.summary["accepted_est"] == signed.summary["n_est"]
    assert signed.summary["rejected"] == 0


def test_no_key_in_summary_episode_or_log(key: Path, tmp_path: Path) -> None:
    task = load_task(PAPER).with_overrides(duration_s=0.5)
    out = tmp_path / "out"
    run_episode(
        task,
        0,
        transport="can",
        transport_options={"interface": "virtual"},
        link=LinkSettings(kind="ideal"),
        key_file=key,
        out_dir=out,
    )
    master = load_key_file(key)
    keys = derive_keys(master)
    secrets = [master._key] + [keys.key(d) for d in DIRECTIONS]
    texts = [key.read_text().split()[1]] + [s.hex() for s in secrets]
    files = [p for p in out.rglob("*") if p.is_file()]
    assert {p.name for p in files} >= {"summary.json", "episode.npz", "can.log"}
    for p in files:
        raw = p.read_bytes()
        blobs = [raw]
        if zipfile.is_zipfile(p):
            with zipfile.ZipFile(p) as z:
                blobs += [z.read(n) for n in z.namelist()]
        for blob in blobs:
            low = blob.lower()
            for s in secrets:
                assert s not in blob, p
            for t in texts:
                assert t.encode() not in low and t[:16].encode() not in low, p
    s = json.loads((out / "summary.json").read_text())
    assert s["authenticated"] is True


def test_watchdog_runs_until_the_first_policy_takes_effect(key: Path) -> None:
    """A delayed link: no policy covers the first steps, the safe action does."""
    from evtele.control.safe import safe_action

    task = load_task(PAPER).with_overrides(duration_s=1.0, replan_period_s=0.5)
    setup = build_setup(task, 0, link=LinkSettings(kind="timed", latency_s=0.05), key_file=key)
    try:
        res = run_closed_loop(setup)
    finally:
        setup.transport.close()
        setup.security.close()
    a, s = res.arrays, res.summary
    first = setup.robot.timeline.policy_at(task.n_steps - 1)
    assert first is not None
    k_on = min(k for k in range(task.n_steps) if setup.robot.timeline.policy_at(k) is not None)
    assert k_on >= 5  # 50 ms of latency
    assert np.all(a["watchdog"][:k_on] == 1) and np.all(a["watchdog"][k_on:] == 0)
    assert s["watchdog_steps"] == k_on
    robot = task.load_robot()
    for k in range(k_on):
        assert np.array_equal(a["u"][k], safe_action(robot, a["x_hat"][k]))


def test_cli_key_and_the_unauthenticated_warning(
    key: Path, tmp_path: Path, capsys, monkeypatch
) -> None:
    import evtele.cli

    # once per process: an earlier CAN run of this test session may have said it already
    monkeypatch.setattr(evtele.cli, "_WARNED_UNAUTHENTICATED", False)
    base = ["run", "--duration", "0.05", "--transport", "can"]
    assert main(base) == 0
    err = capsys.readouterr().err
    assert err.count("unauthenticated") == 1 and "--key FILE" in err
    assert main(base) == 0  # once per process
    assert "unauthenticated" not in capsys.readouterr().err
    from evtele import cli

    cli._WARNED_UNAUTHENTICATED = False
    assert main([*base, "--insecure"]) == 0
    assert "unauthenticated" not in capsys.readouterr().err
    out = tmp_path / "o"
    assert main([*base, "--key", str(key), "--out", str(out)]) == 0
    assert "unauthenticated" not in capsys.readouterr().err
    assert json.loads((out / "summary.json").read_text())["authenticated"] is True
    key.chmod(0o644)
    assert main([*base, "--key", str(key)]) == 2
    err = capsys.readouterr().err
    assert "chmod 600" in err and err.count("\n") == 1


def _equal(a: np.ndarray, b: np.ndarray) -> bool:
    """Bit for bit, NaN equal to NaN where the dtype has one (some arrays hold strings)."""
    return bool(np.array_equal(a, b, equal_nan=np.asarray(a).dtype.kind in "fc"))
