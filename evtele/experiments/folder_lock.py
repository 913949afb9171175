"""One sweep per folder at a time, and one task per folder.

Two sweeps writing into one folder would interleave their records and
overwrite each other's CSVs; a sweep of another task would mix its records in
(the records' keys carry the thresholds and seed, not the task).
:func:`claim_folder` takes an exclusive, non-blocking ``flock`` on
``DIR/.lock`` for as long as the sweep runs (the kernel releases it when the
process dies, so a killed sweep leaves no stale lock), and refuses a folder
whose stored records were made with another task configuration.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from collections.abc import Iterator
from pathlib import Path

from evtele.errors import ConfigError

__all__ = ["claim_folder", "stored_fingerprint"]

LOCK_NAME = ".lock"


def stored_fingerprint(out_dir: str | Path) -> str | None:
    """Task fingerprint of the first readable record in ``DIR/episodes/``, if any."""
    root = Path(out_dir) / "episodes"
    if not root.is_dir():
        return None
    for p in sorted(root.glob("*.json")):
        try:
            fp = json.loads(p.read_text()).get("task_fingerprint")
        except (OSError, ValueError, AttributeError):
            continue
        if fp:
            return str(fp)
    return None


def check_same_task(out_dir: str | Path, fingerprint: str) -> None:
    """Refuse ``out_dir`` if it holds records of another task configuration."""
    found = stored_fingerprint(out_dir)
    if found is not None and found != fingerprint:
        raise ConfigError(
            f"--out {str(out_dir)!r} holds episodes of another task configuration "
            f"(fingerprint {found}, this task {fingerprint}); use another --out"
        )


@contextlib.contextmanager
def claim_folder(out_dir: str | Path, fingerprint: str | None = None) -> Iterator[Path]:
    """Hold ``out_dir`` for one sweep; :class:`ConfigError` if another sweep holds it."""
    out = Path(out_dir)
    if fingerprint is not None:
        check_same_task(out, fingerprint)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    fd = os.open(out / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    ok = False
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            other = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            raise ConfigError(
                f"--out {str(out)!r} is in use by another sweep (pid {other}); wait for it "
                f"or use another --out"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield out
        ok = True
    finally:
        os.close(fd)  # releases the lock
        if created and not ok and [p.name for p in out.iterdir()] == [LOCK_NAME]:
            (out / LOCK_NAME).unlink()  # a sweep refused before any work leaves nothing
            out.rmdir()
