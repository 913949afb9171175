"""How evtele's kernels load from numba's cache (evtele/_jit.py), beyond numba's
own path: a loaded kernel's LLVM bitcode is parsed only when a compilation links
it in, and the symbols the machine code defines are the ones numba registers.

Timing is measured by ``tools/bench_episode.py``; these tests pin what could
change silently: that a cache load parses no bitcode, that the names taken from
the ELF symbol table are numba's, and that linking still works.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from evtele._jit import elf_defined_symbols


def _run(code: str, *args: str, **env: str) -> list:
    r = subprocess.run(
        [sys.executable, "-c", code, *args],
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1", **env},
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


#: Counts numba's bitcode parses (``llvmlite.binding.parse_bitcode``, which numba
#: calls through the module) while one of evtele's kernels loads from its cache,
#: then while a new kernel that calls it is compiled.
_LINK_CHILD = """
import json, sys
import llvmlite.binding as ll
import numpy as np
parsed = []
_parse = ll.parse_bitcode
def counting(data):
    parsed.append(len(data))
    return _parse(data)
ll.parse_bitcode = counting
import evtele._linalg as L
out = np.empty((2, 2))
L.symmetrize(np.array([[1.0, 2.0], [4.0, 3.0]]), out)
loaded = len(parsed)
sys.path.insert(0, sys.argv[1])
import caller_kernel
value = caller_kernel.doubled_sum(np.array([[1.0, 2.0], [4.0, 3.0]]))
print(json.dumps([out.tolist(), loaded, len(parsed), value]))
"""

_CALLER = """
import numba
import numpy as np
from evtele._linalg import symmetrize


@numba.njit  # no cache: compiled in every process, linking symmetrize in
def doubled_sum(a):
    out = np.empty_like(a)
    symmetrize(a, out)
    return 2.0 * out.sum()
"""


def test_a_cached_kernel_loads_without_parsing_its_bitcode_and_links_on_demand(tmp_path):
    (tmp_path / "caller_kernel.py").write_text(_CALLER)
    _run(_LINK_CHILD, str(tmp_path))  # warm-up: symmetrize in the cache (a fresh clone compiles)
    sym = [[1.0, 3.0], [3.0, 3.0]]
    out, loaded, total, value = _run(_LINK_CHILD, str(tmp_path))
    assert out == sym and value == 20.0
    assert loaded == 0  # the cache load parsed no bitcode ...
    assert total >= 1  # ... the caller's compilation parsed symmetrize's to link it in
    out, loaded, total, value = _run(_LINK_CHILD, str(tmp_path), EVTELE_NUMBA_FAST_LOAD="0")
    assert out == sym and value == 20.0 and loaded >= 1  # numba's own load parses it


#: Every library that a short paper episode loads lazily: the names registered
#: from its machine code, and the names numba registers from its parsed bitcode
#: (the functions and global variables that the module defines).
_SYMBOLS_CHILD = """
import json
import llvmlite.binding as ll
from evtele import _jit
seen = []
_lazily = _jit._unserialize_lazily
def recording(codegen, serialized):
    name, kind, data = serialized
    if kind == "object":
        seen.append((name, data[0], data[1]))
    return _lazily(codegen, serialized)
_jit._unserialize_lazily = recording
from evtele.robot import SHIPPED_ROBOTS_DIR
from evtele.sim.episode import run_episode
from evtele.sim.task import load_task
task = load_task(SHIPPED_ROBOTS_DIR / "two_link_arm" / "reach.toml")
run_episode(task.with_overrides(duration_s=0.3), seed=1)
rows = []
for name, obj, bitcode in seen:
    mod = ll.parse_bitcode(bitcode)
    numbas = {g.name for group in (mod.functions, mod.global_variables) for g in group
              if not g.is_declaration}
    rows.append([name, sorted(_jit.elf_defined_symbols(obj)), sorted(numbas)])
print(json.dumps(rows))
"""


@pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="numba's machine code is ELF on Linux only"
)
def test_the_symbols_read_from_the_machine_code_are_the_ones_numba_registers():
    _run(_SYMBOLS_CHILD)  # warm-up
    rows = _run(_SYMBOLS_CHILD)
    assert len(rows) >= 5  # the episode's kernels, loaded from the cache
    for name, from_elf, from_bitcode in rows:
        assert from_elf == from_bitcode and from_elf, name


def test_other_object_formats_are_left_to_numba():
    assert elf_defined_symbols(b"\xcf\xfa\xed\xfe" + bytes(60)) is None  # Mach-O
    assert elf_defined_symbols(b"\x7fELF\x01\x01" + bytes(58)) is None  # 32-bit
    assert elf_defined_symbols(b"\x7fELF\x02\x01\x01") is None  # truncated


_YAML_CHILD = """
import json, os, sys
import evtele._jit  # imports numba
from numba.core import config
before = [config.DISABLE_PERFORMANCE_WARNINGS, "yaml" in sys.modules]
with open(".numba_config.yaml", "w") as f:  # numba reads it when its configuration reloads
    f.write("disable_performance_warnings: 1\\n")
config.reload_config()
import yaml
print(json.dumps(before + [config.DISABLE_PERFORMANCE_WARNINGS, yaml.safe_load("a: 2")]))
"""


def test_numba_still_reads_its_yaml_configuration(tmp_path):
    """numba is imported without PyYAML where there is no .numba_config.yaml, yet
    reads one that appears later (PyYAML imported then), and one that is there at
    start; PyYAML itself works for anyone who imports it."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}

    def child() -> list:
        r = subprocess.run(
            [sys.executable, "-c", _YAML_CHILD],
            capture_output=True,
            text=True,
            timeout=300,
            cwd=tmp_path,
            env=env,
        )
        assert r.returncode == 0, r.stderr[-3000:]
        return json.loads(r.stdout.strip().splitlines()[-1])

    assert child() == [0, False, 1, {"a": 2}]
    assert child() == [1, True, 1, {"a": 2}]  # the file from the first child, read at import


#: The runtime (NRT) under a name of the test's own, then a kernel that allocates
#: (``doubled_sum``, compiled here, linked with the runtime) and a cached one.
_RUNTIME_CHILD = """
import json, sys
import numpy as np
from evtele import _jit
_jit.RUNTIME_CACHE_PREFIX = sys.argv[2]
import evtele._linalg as L
from numba.core.runtime import rtsys
out = np.empty((2, 2))
L.symmetrize(np.array([[1.0, 2.0], [4.0, 3.0]]), out)
kind = type(rtsys.library).__name__
sys.path.insert(0, sys.argv[1])
import caller_kernel
value = caller_kernel.doubled_sum(np.array([[1.0, 2.0], [4.0, 3.0]]))
print(json.dumps([kind, out.tolist(), value]))
"""


def test_the_runtime_loads_from_its_cache_file_and_a_bad_file_is_compiled_again(tmp_path):
    import uuid

    from evtele import _linalg

    (tmp_path / "caller_kernel.py").write_text(_CALLER)
    prefix = f"test-runtime-{uuid.uuid4().hex}-"
    folder = _linalg.symmetrize._cache._cache_path  # beside the kernels' cache entries

    def files() -> list:
        return sorted(p for p in os.listdir(folder) if p.startswith(prefix))

    try:
        sym = [[1.0, 3.0], [3.0, 3.0]]
        assert _run(_RUNTIME_CHILD, str(tmp_path), prefix) == ["JITCodeLibrary", sym, 20.0]
        (name,) = files()  # compiled by numba, its machine code saved
        assert _run(_RUNTIME_CHILD, str(tmp_path), prefix) == ["_LazyLinkingLibrary", sym, 20.0]
        path = os.path.join(folder, name)
        with open(path, "wb") as f:
            f.write(b"not a pickle")
        assert _run(_RUNTIME_CHILD, str(tmp_path), prefix) == ["JITCodeLibrary", sym, 20.0]
        assert _run(_RUNTIME_CHILD, str(tmp_path), prefix) == ["_LazyLinkingLibrary", sym, 20.0]
        assert files() == [name]
        key = name[len(prefix) :]
        other = _run(
            "import json, evtele._linalg as L, numpy as np; from evtele import _jit;"
            "from numba.core.registry import cpu_target as t;"
            "from numba.core.runtime import nrtdynmod as n;"
            "m, _ = n.create_nrt_module(t.target_context);"
            "print(json.dumps(_jit._runtime_key(t.target_context.codegen(), str(m))))",
            NUMBA_OPT="2",
        )
        assert other != key  # another numba setting, another file
    finally:
        for p in files():
            os.unlink(os.path.join(folder, p))


_SCIPY_CHILD = """
import json, sys
from evtele.cli import main
assert main(["run", "--duration", "0.2", "--quiet"]) == 0
from evtele import native
names = ["scipy.linalg.cython_blas", "scipy.linalg.cython_lapack"]
before = ["scipy.linalg" in sys.modules] + [
    getattr(sys.modules.get(n), "_evtele_stand_in", False) for n in names]
dgemm = native.dgemm_capsule()
import scipy.linalg
import scipy.linalg.cython_lapack as lapack
print(json.dumps(before + [
    dgemm is not None and dgemm is scipy.linalg.cython_blas.__pyx_capi__["dgemm"],
    scipy.linalg.cython_blas is sys.modules[names[0]],
    "dgesv" in lapack.__pyx_capi__,
    sorted(scipy.linalg.__all__),
    scipy.linalg.solve([[2.0, 0.0], [0.0, 4.0]], [2.0, 2.0]).tolist(),
]))
"""


def test_scipys_cython_blas_loads_alone_and_scipy_linalg_still_imports_whole():
    fast = _run(_SCIPY_CHILD)
    assert fast[:3] == [False, False, True]  # BLAS loaded alone, LAPACK not needed yet
    assert fast[3:6] == [True, True, True]
    assert fast[7] == [1.0, 0.5]
    plain = _run(_SCIPY_CHILD, EVTELE_NUMBA_FAST_LOAD="0")  # numba's own: no stand-ins
    assert plain[:3] == [True, False, False] and plain[3:] == fast[3:]  # the same __all__


_TYPEOF_CHILD = """
import json, sys
import numpy as np
import evtele._jit  # noqa: F401
import numba
ro = np.arange(6.0).reshape(2, 3)
ro.setflags(write=False)
arrays = [np.eye(3), np.asfortranarray(np.eye(3)), np.eye(4)[::2], ro,
          np.zeros(3, dtype=np.int32), np.zeros((2, 2), dtype=np.complex128), np.float64(1.0)]
types_before = [str(numba.typeof(a)) for a in arrays]
masked_before = "numpy.ma" in sys.modules
try:
    numba.typeof(np.ma.masked_array(np.eye(2)))
    refused = None
except numba.core.errors.NumbaTypeError as err:
    refused = str(err)
print(json.dumps([masked_before, types_before, refused, [str(numba.typeof(a)) for a in arrays]]))
"""


def test_typeof_of_arrays_is_numbas_without_importing_numpy_ma():
    fast = _run(_TYPEOF_CHILD)
    plain = _run(_TYPEOF_CHILD, EVTELE_NUMBA_FAST_LOAD="0")
    assert fast[0] is False and plain[0] is True  # numba's own imports numpy.ma at once
    assert fast[1:] == plain[1:]  # the same types; a masked array still refused
    assert "MaskedArray" in fast[2] and fast[1] == fast[3]


def test_fast_load_only_on_the_numba_releases_it_was_tested_against(monkeypatch):
    """The fast load replaces private functions of numba's: a release it was not
    tested against (a newer numba allowed by pyproject's floor) loads numba's way."""
    from evtele import _jit

    assert _jit._tested_numba("0.68.1") and _jit._tested_numba("0.68.0rc1")
    assert not _jit._tested_numba("0.69.0") and not _jit._tested_numba("0.6.8")
    monkeypatch.delenv("EVTELE_NUMBA_FAST_LOAD", raising=False)
    monkeypatch.setattr(_jit.numba, "__version__", "0.70.0")
    assert not _jit.fast_load_enabled()
    monkeypatch.setattr(_jit.numba, "__version__", "0.68.1")
    assert _jit.fast_load_enabled()
    monkeypatch.setenv("EVTELE_NUMBA_FAST_LOAD", "0")
    assert not _jit.fast_load_enabled()
