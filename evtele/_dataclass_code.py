"""The compiled methods of dataclasses, kept between starts of the command line.

``dataclasses`` writes the source of each class's ``__init__``, ``__repr__``,
``__eq__``, ``__setattr__``, ``__delattr__`` and ``__hash__`` and compiles it,
at every import: the 48 dataclasses a plain ``evtele run`` imports spend 0.02
CPU s compiling 225 such functions, a third of evtele's own import time. As
``.pyc`` files do for modules, :func:`cached_dataclass_code` keeps those code
objects (``marshal``) in a file beside evtele's ``.pyc`` files, keyed by their
source text, and while it is active ``dataclasses`` executes the stored code
object for a text it has compiled before instead of compiling it again. The
code object is the one ``compile`` returns for that text, so every method is
the same; a text not in the file is compiled as ``dataclasses`` does and added.

Only :func:`evtele.cli.entry` uses it, around the start-up of a command;
``EVTELE_DATACLASS_CODE=0`` turns it off, and it does nothing on a Python whose
``dataclasses`` is not the one it was written for (3.11's).
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import marshal
import os
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from types import CodeType
from typing import Any

__all__ = ["cached_dataclass_code", "CACHE_ENV", "cache_path"]

#: ``EVTELE_DATACLASS_CODE=0`` in the environment: dataclasses compile as always.
CACHE_ENV = "EVTELE_DATACLASS_CODE"
#: More entries than this and the file starts afresh (texts no class uses any more).
MAX_ENTRIES = 5000
_CREATE_FN_ARGS = ("name", "args", "body", "globals", "locals", "return_type")


def cache_path() -> Path:
    """The file: in evtele's ``__pycache__``, named for this Python's bytecode."""
    tag = sys.implementation.cache_tag or "python"
    return Path(__file__).resolve().parent / "__pycache__" / f"dataclass-code.{tag}.marshal"


def _supported() -> bool:
    fn = getattr(dataclasses, "_create_fn", None)
    code = getattr(fn, "__code__", None)
    return (
        sys.version_info[:2] == (3, 11)
        and code is not None
        and code.co_varnames[: len(_CREATE_FN_ARGS)] == _CREATE_FN_ARGS
        and code.co_kwonlyargcount == 3
    )


def _read(path: Path) -> dict[str, CodeType]:
    try:
        with open(path, "rb") as f:
            magic, table = marshal.load(f)
    except (OSError, EOFError, ValueError, TypeError):
        return {}
    if magic != importlib.util.MAGIC_NUMBER or not isinstance(table, dict):
        return {}
    return {k: v for k, v in table.items() if isinstance(k, str) and isinstance(v, CodeType)}


def _write(path: Path, table: dict[str, CodeType]) -> None:
    try:
        path.parent.mkdir(exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", dir=path.parent)
        try:
            umask = os.umask(0)
            os.umask(umask)
            os.fchmod(fd, 0o666 & ~umask)  # as the .pyc files beside it
            with os.fdopen(fd, "wb") as f:
                marshal.dump((importlib.util.MAGIC_NUMBER, table), f)
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
    except OSError:  # a read-only install: compiled at every start, as before
        pass


@contextlib.contextmanager
def cached_dataclass_code(path: Path | None = None) -> Iterator[None]:
    """While active, dataclasses reuse the code objects stored in ``path``
    (default :func:`cache_path`); the file is updated on exit if a text was new."""
    if os.environ.get(CACHE_ENV, "1") == "0" or not _supported():
        yield
        return
    path = cache_path() if path is None else path
    table = _read(path)
    added: dict[str, CodeType] = {}
    missing = dataclasses.MISSING
    stdlib_create_fn = dataclasses._create_fn  # type: ignore[attr-defined]

    def create_fn(
        name: str,
        args: list[str],
        body: list[str],
        *,
        globals: dict[str, Any] | None = None,
        locals: dict[str, Any] | None = None,
        return_type: Any = missing,
    ) -> Any:
        # dataclasses._create_fn of Python 3.11, line for line, but for
        # where the code object comes from
        if locals is None:
            locals = {}
        return_annotation = ""
        if return_type is not missing:
            locals["_return_type"] = return_type
            return_annotation = "->_return_type"
        joined_args = ",".join(args)
        joined_body = "\n".join(f"  {b}" for b in body)
        txt = f" def {name}({joined_args}){return_annotation}:\n{joined_body}"
        local_vars = ", ".join(locals.keys())
        txt = f"def __create_fn__({local_vars}):\n{txt}\n return {name}"
        code = table.get(txt)
        if code is None:
            # exec(txt) inside dataclasses compiles with no __future__ flags
            code = compile(txt, "<string>", "exec", dont_inherit=True)
            table[txt] = added[txt] = code
        ns: dict[str, Any] = {}
        exec(code, globals, ns)
        return ns["__create_fn__"](**locals)

    dataclasses._create_fn = create_fn  # type: ignore[attr-defined]
    try:
        yield
    finally:
        dataclasses._create_fn = stdlib_create_fn  # type: ignore[attr-defined]
        if added:
            _write(path, added if len(table) > MAX_ENTRIES else table)
