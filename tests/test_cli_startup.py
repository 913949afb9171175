"""The start-up and exit of the command line (issue 15): what a plain ``evtele run``
imports, and that the entry point's fast exit loses nothing.

Timing is measured by ``tools/bench_episode.py``, never here; these tests pin what a
regression could undo without a timing test noticing: an import that comes back, an
exit that drops output, an exit code or an ``atexit`` handler.
"""

from __future__ import annotations

import gc
import json
import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from evtele import cli
from evtele.sim.episode import GUARANTEE_VIOLATED_EXIT

ROOT = Path(__file__).resolve().parent.parent

#: Modules a plain ``evtele run`` (memory transport, no key, no viewer) has no use
#: for; each used to come in through the command line's imports (python-can,
#: can-isotp and the live nodes through ``evtele.live.commands``).
NOT_IMPORTED_BY_A_PLAIN_RUN = (
    "can",
    "isotp",
    "cryptography",
    "evtele.live.bus",
    "evtele.live.driver",
    "evtele.live.robot",
    "evtele.live.operator",
    "evtele.transport.can",
    "evtele.security.session",
    "evtele.experiments",
    "evtele.viz",
    "dask",
    "distributed",
    "meshcat",
    "matplotlib",
    "tqdm",
    "yaml",  # numba's configuration imports it for a .numba_config.yaml (evtele._jit)
    # numba's compiled BLAS calls and evtele.native import scipy's cython_blas: alone
    # (evtele._jit), not after the package's body with its whole linear algebra
    "scipy.linalg",
    "numpy.f2py",
    "unittest",
    "numpy.ma",  # numba's typeof of an array asked whether it is masked (evtele._jit)
)


def _env(**extra: str) -> dict[str, str]:
    """The environment of a child: stdout to a pipe block-buffered, as for a user
    (``PYTHONUNBUFFERED`` would hide an exit that does not flush it)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1", **extra}
    env.pop("PYTHONUNBUFFERED", None)
    return env


def _python(code: str, *args: str):
    return subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=300, env=_env()
    )


def test_a_plain_run_imports_none_of_what_it_does_not_use():
    code = (
        "import json, sys\n"
        "from evtele.cli import main\n"
        "assert main(['run', '--duration', '0.05']) == 0\n"
        "print('MODULES ' + json.dumps(sorted(sys.modules)))\n"
    )
    r = _python(code)
    assert r.returncode == 0, r.stderr[-2000:]
    line = next(x for x in r.stdout.splitlines() if x.startswith("MODULES "))
    loaded = set(json.loads(line.split(" ", 1)[1]))
    assert "evtele.live.commands" in loaded  # it registers the live commands
    assert "evtele.sim.episode" in loaded
    unexpected = [m for m in NOT_IMPORTED_BY_A_PLAIN_RUN if m in loaded]
    assert not unexpected, f"a plain 'evtele run' imported {unexpected}"


def test_the_live_package_still_gives_its_names_on_first_use():
    import evtele.live as live

    for name in live.__all__:
        obj = getattr(live, name)
        assert obj.__name__ == name and obj.__module__.startswith("evtele.live.")
    assert set(live.__all__) <= set(dir(live))
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        live.nothing  # noqa: B018


def _arrays(folder: Path) -> dict[str, np.ndarray]:
    with np.load(folder / "episode.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _frames(can_log: Path) -> list[str]:
    """The frames of a can.log, without their wall-clock stamp and bus channel name."""
    text = can_log.read_text()
    assert text.endswith("\n")  # the last line is complete
    return [line.split(" ", 2)[2] for line in text.splitlines()]


@pytest.mark.parametrize("transport", ["memory", "can"])
def test_the_entry_points_fast_exit_writes_the_same_complete_outputs(tmp_path, transport):
    """``python -m evtele run --out``, with the fast exit and with the full teardown:
    the same arrays bit for bit, a complete summary on stdout and on disk (and the
    same frames in can.log), exit 0."""
    outs = {}
    for mode in ("1", "0"):
        out = tmp_path / f"fast{mode}"
        argv = ["run", "--duration", "0.3", "--out", str(out), "--transport", transport]
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "evtele",
                *argv,
                *(["--insecure"] if transport == "can" else []),
            ],
            capture_output=True,
            text=True,
            timeout=300,
            env=_env(**{cli.FAST_EXIT_ENV: mode}),
        )
        assert r.returncode == 0, r.stderr[-2000:]
        assert f"results in {out}/" in r.stdout.splitlines()[-1]  # the last line printed
        summary = json.loads((out / "summary.json").read_text())
        assert summary["n_steps"] == 30 and summary["transport"] == transport
        frames = _frames(out / "can.log") if transport == "can" else []
        outs[mode] = (_arrays(out), summary, frames)
    (fast, s_fast, f_fast), (full, s_full, f_full) = outs["1"], outs["0"]
    assert fast.keys() == full.keys() and fast
    for k in fast:
        assert fast[k].dtype == full[k].dtype and np.array_equal(fast[k], full[k]), k
    assert f_fast == f_full and (f_fast or transport == "memory")
    s_fast.pop("wall_time_s"), s_full.pop("wall_time_s")
    assert s_fast == s_full


_ENTRY_WITH_ATEXIT = """
import atexit, sys
from pathlib import Path
flag = Path(sys.argv[1])
atexit.register(lambda: flag.write_text("atexit ran"))
if sys.argv[2] == "violate":  # a run whose guarantee fails (as in tests/test_link.py)
    from evtele.triggers import EstimationTrigger
    EstimationTrigger.decide = lambda self, a, b: (False, 99.0)
from evtele.cli import entry
sys.argv = ["evtele"] + sys.argv[3:]
entry()
"""


@pytest.mark.parametrize(
    "case,argv,code,needle",
    [
        ("ok", ["run", "--duration", "0.1"], 0, "realised cost"),
        (
            "violate",
            ["run", "--duration", "1", "--delta-est", "0.5"],
            GUARANTEE_VIOLATED_EXIT,
            "FACT VIOLATION",
        ),
        ("bad", ["run", "--delta-est", "-1"], 2, "evtele: error: --delta-est -1"),
        ("bad", ["run", "--no-such-flag"], 2, "evtele: error: unrecognized arguments"),
    ],
)
def test_the_entry_point_exits_with_the_commands_code_after_its_atexit_handlers(
    tmp_path, case, argv, code, needle
):
    flag = tmp_path / "flag"
    r = _python(_ENTRY_WITH_ATEXIT, str(flag), case, *argv)
    assert r.returncode == code, r.stderr[-2000:]
    assert needle in r.stdout + r.stderr
    assert flag.read_text() == "atexit ran"
    if code == 2:
        assert len(r.stderr.strip().splitlines()) == 1  # one line, no traceback


def test_the_fast_exit_is_only_for_run_and_waits_for_no_thread(monkeypatch):
    monkeypatch.delenv(cli.FAST_EXIT_ENV, raising=False)
    assert cli._fast_exit_ok("run")
    for cmd in (None, "sweep", "reproduce", "live", "demo", "robot", "operator"):
        assert not cli._fast_exit_ok(cmd), cmd
    monkeypatch.setenv(cli.FAST_EXIT_ENV, "0")
    assert not cli._fast_exit_ok("run")
    monkeypatch.delenv(cli.FAST_EXIT_ENV)
    release = threading.Event()
    worker = threading.Thread(target=release.wait)  # not a daemon: an exit would join it
    worker.start()
    try:
        assert not cli._fast_exit_ok("run")
    finally:
        release.set()
        worker.join()
    daemon = threading.Thread(target=release.wait, daemon=True)
    release.clear()
    daemon.start()
    try:
        assert cli._fast_exit_ok("run")
    finally:
        release.set()
        daemon.join()


def test_main_returns_and_leaves_the_collector_as_it_was(capsys):
    assert gc.isenabled()
    assert cli.main(["--version"]) == 0
    assert cli.main(["run", "--delta-est", "-1"]) == 2
    assert gc.isenabled()
    capsys.readouterr()


def test_the_entry_point_of_other_commands_is_a_normal_exit(monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["evtele", "--version"])
    with pytest.raises(SystemExit) as exc:
        cli.entry()
    assert exc.value.code == 0 and gc.isenabled()
    assert capsys.readouterr().out.strip().startswith("evtele ")


def test_the_console_script_and_both_modules_use_the_entry_point():
    text = (ROOT / "pyproject.toml").read_text()
    assert 'evtele = "evtele.cli:entry"' in text
    assert "entry()" in (ROOT / "evtele" / "__main__.py").read_text()
    r = _python(
        "import runpy, sys; sys.argv = ['x', '--version']; "
        "runpy.run_module('evtele.cli', run_name='__main__')"
    )
    assert r.returncode == 0 and r.stdout.startswith("evtele "), r.stderr


_KERNEL_MODULE = """
from evtele._jit import njit


@njit(cache=True)
def plus_one(x):
    return x + 1.0
"""

_EXTENSIONS_CHILD = """
import json, sys
import numpy as np
from numba.core import entrypoints
import evtele._linalg as L
L.symmetrize(np.eye(3), np.empty((3, 3)))  # cached by the warm-up child
after_cached = entrypoints._already_initialized
sys.path.insert(0, sys.argv[1])
import new_kernel
value = new_kernel.plus_one(1.0)
print(json.dumps([after_cached, entrypoints._already_initialized, value]))
"""


def test_numbas_extensions_wait_for_a_compilation(tmp_path):
    """A kernel loaded from the cache does not run numba's extension entry points
    (0.01 s of the start-up); a kernel that must be compiled runs them first, as
    numba does. With ``EVTELE_NUMBA_FAST_LOAD=0``, numba's own order."""
    (tmp_path / "new_kernel.py").write_text(_KERNEL_MODULE)

    def child(**env: str) -> list:
        r = subprocess.run(
            [sys.executable, "-c", _EXTENSIONS_CHILD, str(tmp_path)],
            capture_output=True,
            text=True,
            timeout=300,
            env=_env(**env),
        )
        assert r.returncode == 0, r.stderr[-2000:]
        return json.loads(r.stdout.strip().splitlines()[-1])

    child()  # warm-up: evtele's kernel in the cache (a fresh clone compiles it here)
    shutil.rmtree(tmp_path / "__pycache__", ignore_errors=True)
    assert child() == [False, True, 2.0]  # new_kernel compiled: extensions first
    assert child() == [False, False, 2.0]  # new_kernel from its cache: none
    assert child(EVTELE_NUMBA_FAST_LOAD="0") == [True, True, 2.0]


def test_the_summarys_package_versions_are_importlib_metadatas(tmp_path, monkeypatch):
    """``installed_version`` reads METADATA's header lines (the summary's versions,
    after the loop) instead of parsing the whole file; the same answer as
    ``importlib.metadata.version`` for every installed distribution, and for
    METADATA files it does not read itself."""
    from importlib import metadata

    from evtele.sim.episode import installed_version

    names = {d.metadata["Name"] for d in metadata.distributions()}
    assert len(names) > 20
    for name in names:
        assert installed_version(name) == metadata.version(name), name
    odd = {
        "folded": "Metadata-Version: 2.1\nName: folded\nVersion: 1.0\n .post1\n\nbody\n",
        "late": "Metadata-Version: 2.1\nName: late\nSummary: x\n\nVersion: 9\n",
        "spaced": "Metadata-Version: 2.1\nName: spaced\nVERSION:  \t2.0 \n",
        "crlf": "Metadata-Version: 2.1\r\nName: crlf\r\nVersion: 3.0\r\n",
    }
    for name, text in odd.items():
        info = tmp_path / f"{name}-0.dist-info"
        info.mkdir()
        (info / "METADATA").write_text(text, newline="")
    monkeypatch.syspath_prepend(str(tmp_path))
    for name in odd:
        try:
            expected = metadata.version(name)
        except KeyError:  # no Version header: importlib.metadata's own error
            with pytest.raises(KeyError):
                installed_version(name)
            continue
        assert installed_version(name) == expected, name
    with pytest.raises(metadata.PackageNotFoundError):
        installed_version("no-such-distribution-here")
