"""Output paths checked before any work starts.

A run that fails only when it writes its results, after the whole episode, has
lost them. :func:`check_output_dir` and :func:`check_output_file` refuse, with
a one-line :class:`~evtele.errors.ConfigError` naming the flag, every path that
cannot take the output: an empty name, a file where a folder is wanted (or the
reverse), a path under a file, a kernel file system (/proc, /sys, /dev) or a
folder that cannot be written. The check creates a probe file and removes it
again, with every folder it had to create, so a refused run writes nothing.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from evtele.errors import ConfigError

__all__ = ["check_output_dir", "check_output_file"]

_KERNEL_FS = ("/proc", "/sys", "/dev")


def _common(text: str | Path, flag: str, what: str) -> Path:
    s = str(text)
    if not s.strip():
        raise ConfigError(f"{flag} '': give a {what} name, e.g. {flag} out/run1")
    if "\0" in s:
        raise ConfigError(f"{flag} {s!r}: a path cannot hold a NUL character")
    p = Path(os.path.abspath(os.path.expanduser(s)))
    for fs in _KERNEL_FS:
        if p == Path(fs) or Path(fs) in p.parents:
            raise ConfigError(f"{flag} {s!r} is under {fs}, not a place for files; choose another")
    anc = p.parent
    while not os.path.lexists(anc):
        anc = anc.parent
    if not os.path.isdir(anc):
        raise ConfigError(f"{flag} {s!r} lies under {str(anc)!r}, which is a file, not a folder")
    return p


def _probe(folder: Path, flag: str, s: str, name: str | None = None) -> None:
    """Create ``folder`` (and its missing parents) and a file in it (``name`` if given and
    new, else a temporary name); remove all again."""
    missing = []
    d = folder
    while not os.path.lexists(d):
        missing.append(d)
        d = d.parent
    created: list[Path] = []
    try:
        for m in reversed(missing):
            m.mkdir()
            created.append(m)
        if name is not None and not os.path.lexists(folder / name):
            fd = os.open(folder / name, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            os.close(fd)
            os.unlink(folder / name)
        else:
            fd, tmp = tempfile.mkstemp(prefix=".evtele-probe-", dir=folder)
            os.close(fd)
            os.unlink(tmp)
    except OSError as err:
        raise ConfigError(
            f"{flag} {s!r} cannot be written ({err.strerror or err}); choose another place"
        ) from None
    finally:
        for m in reversed(created):
            try:
                m.rmdir()
            except OSError:
                pass


def check_output_dir(text: str | Path, flag: str = "--out") -> Path:
    """The folder ``text`` as a :class:`Path`, if evtele can write its results there."""
    p = _common(text, flag, "folder")
    if os.path.lexists(p) and not os.path.isdir(p):
        raise ConfigError(f"{flag} {str(text)!r} is a file, not a folder; choose a folder")
    _probe(p, flag, str(text))
    return Path(str(text)).expanduser()


def check_output_file(text: str | Path, flag: str) -> Path:
    """The file ``text`` as a :class:`Path`, if evtele can write it (it may exist)."""
    p = _common(text, flag, "file")
    if os.path.isdir(p):
        raise ConfigError(f"{flag} {str(text)!r} is a folder; give a file name")
    if os.path.lexists(p) and not os.access(p, os.W_OK):
        raise ConfigError(f"{flag} {str(text)!r} exists and cannot be overwritten")
    _probe(p.parent, flag, str(text), p.name)
    return Path(str(text)).expanduser()
