"""``njit`` for evtele's kernels: numba's, with a faster load from its on-disk cache.

Before numba loads its first cached kernel it "refreshes" its compiler: it
imports and registers every implementation it could ever compile (its whole
numpy, linear algebra, random, typed-container and datetime support, and
scipy.linalg to find BLAS). That took about 0.3 CPU s, a third of a fresh
``evtele run``'s start-up, and loading the machine code of a cached kernel
needs none of it. The cache of a kernel decorated here therefore loads
without that refresh, nor numba's extension entry points (0.01 s, which the
dispatcher runs before any call's first compilation); numba's own path
(extensions, refresh, then load or compile) runs when the cache has no entry
for the call's types, is stale, or fails to load, and numba's compiler
refreshes itself before any compilation. The runtime
(NRT) that kernels which allocate arrays call into is initialised first.

A cache entry holds a kernel's machine code and, for linking it into a kernel
that calls it and is compiled later, its LLVM bitcode. numba parses that bitcode
at every load (0.04 CPU s for the paper episode's kernels, 0.56 MB) to learn the
names of the symbols it defines. Here those names come from the machine code's
ELF symbol table (the same set: a test compares them), and the bitcode is parsed
only if a compilation links the kernel in (see :class:`_LazyLinkingLibrary`);
other object formats are parsed as numba does.

Three more things a fresh process spent before or at its first kernel call:
numba compiles its runtime's LLVM module (NRT) in every process, whose machine
code is now kept beside the kernels' cache entries (:func:`_initialize_runtime`);
numba's ``typeof`` of an array imported ``numpy.ma`` to ask whether the array is
masked (:func:`_typeof_arrays_without_numpy_ma`); and numba's compiled BLAS
calls import ``scipy.linalg.cython_blas``, which ran all of ``scipy.linalg``
first, where the two Cython modules now load alone (:func:`_defer_scipy_linalg`).

``EVTELE_NUMBA_FAST_LOAD=0`` in the environment turns all of this off (numba's
own loading throughout); the loaded machine code is the same either way.

numba's configuration imports PyYAML, where it is installed, to read a
``.numba_config.yaml`` in the working directory should there be one; importing
PyYAML (which compiles its regular expressions) took 0.01 s of every start.
Where there is no such file, numba is imported here with a stand-in for PyYAML
that imports it when numba first uses it (:func:`_import_numba`); anything
imported afterwards gets PyYAML itself.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import os
import struct
import sys
import threading
import types
from collections.abc import Callable
from typing import Any


def _import_numba() -> None:
    """``import numba``, with PyYAML imported only if numba's configuration reads it."""
    yaml_stand_in = (
        "yaml" not in sys.modules
        and not os.path.isfile(".numba_config.yaml")  # numba's file name, read at import
        and importlib.util.find_spec("yaml") is not None
    )
    if not yaml_stand_in:
        import numba  # noqa: F401

        return
    stand_in = types.ModuleType("yaml", "PyYAML, imported on first use (evtele._jit)")

    def first_use(name: str) -> Any:
        if sys.modules.get("yaml") is stand_in:
            del sys.modules["yaml"]
        return getattr(importlib.import_module("yaml"), name)

    stand_in.__getattr__ = first_use  # type: ignore[method-assign]
    sys.modules["yaml"] = stand_in
    try:
        import numba  # noqa: F401
    finally:
        if sys.modules.get("yaml") is stand_in:
            del sys.modules["yaml"]


_import_numba()

import numba  # noqa: E402
from numba.core.codegen import JITCodeLibrary  # noqa: E402

__all__ = ["njit", "fast_load_enabled", "elf_defined_symbols"]


#: The numba releases whose internals the fast load was written and tested against
#: (major.minor). Any other release loads its cache numba's own way: the fast load
#: replaces private functions of numba's, which a new release may change.
TESTED_NUMBA = ("0.68",)


def _tested_numba(version: str) -> bool:
    return ".".join(version.split(".")[:2]) in TESTED_NUMBA


def fast_load_enabled() -> bool:
    """Whether kernels decorated from now on load from the cache without a refresh:
    on the numba releases in :data:`TESTED_NUMBA`, unless ``EVTELE_NUMBA_FAST_LOAD=0``."""
    return os.environ.get("EVTELE_NUMBA_FAST_LOAD", "1") != "0" and _tested_numba(numba.__version__)


#: scipy's BLAS and LAPACK for Cython, whose function pointers numba's compiled
#: linear algebra (a matrix product, a solve) looks up when it first runs.
SCIPY_CYTHON_LINALG = ("scipy.linalg.cython_blas", "scipy.linalg.cython_lapack")
_cython_linalg_lock = threading.Lock()


def _load_cython_linalg(name: str, folder: str) -> types.ModuleType:
    """The extension module ``name`` from ``folder``, without its package's body."""
    import importlib.machinery as machinery

    with _cython_linalg_lock:
        module = sys.modules.get(name)
        if module is not None and not getattr(module, "_evtele_stand_in", False):
            return module
        loaders = (machinery.ExtensionFileLoader, machinery.EXTENSION_SUFFIXES)
        spec = machinery.FileFinder(folder, loaders).find_spec(name)
        if spec is None or spec.loader is None:  # not where scipy keeps it: import it as usual
            sys.modules.pop(name, None)
            return importlib.import_module(name)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
        package = sys.modules.get("scipy.linalg")
        if package is not None:
            setattr(package, name.rsplit(".", 1)[1], module)
        return module


class _AttachCythonLinalg(importlib.abc.MetaPathFinder):
    """When ``scipy.linalg`` is imported after the stand-ins, its attributes
    ``cython_blas`` and ``cython_lapack`` are the modules in ``sys.modules``, set
    before its body runs (where, imported as usual, its extension modules' imports
    of them set them, and its ``__all__`` lists them)."""

    def find_spec(self, fullname: str, path: Any, target: Any = None) -> Any:
        if fullname != "scipy.linalg":
            return None
        sys.meta_path.remove(self)
        import importlib.machinery as machinery

        spec = machinery.PathFinder.find_spec(fullname, path)
        if spec is None or spec.loader is None:
            return spec
        exec_body = spec.loader.exec_module

        def attach_then_exec(module: types.ModuleType) -> None:
            for name in SCIPY_CYTHON_LINALG:  # before the body, which lists them in __all__
                if name in sys.modules:
                    setattr(module, name.rsplit(".", 1)[1], sys.modules[name])
            exec_body(module)

        spec.loader.exec_module = attach_then_exec  # type: ignore[method-assign]
        return spec


def _defer_scipy_linalg() -> None:
    """Stand-ins for :data:`SCIPY_CYTHON_LINALG` that load the extension modules
    alone when numba's compiled code first asks them for a function.

    numba's compiled code imports ``scipy.linalg.cython_blas`` (or
    ``cython_lapack``) when it first calls BLAS; importing that runs the body of
    ``scipy.linalg`` first, which imports all of scipy's linear algebra, its
    array API layer, ``numpy.f2py``, ``numpy.testing`` and ``unittest``: 0.1-0.17 s
    of a fresh ``evtele run``, for two extension modules that import nothing and
    load in 5 ms. The same modules, the same function pointers; ``import
    scipy.linalg`` later works as ever and gets them.
    """
    if "scipy.linalg" in sys.modules or "scipy" not in sys.modules:
        return
    folder = os.path.join(list(sys.modules["scipy"].__path__)[0], "linalg")
    for name in SCIPY_CYTHON_LINALG:
        if name in sys.modules:
            continue
        stand_in = types.ModuleType(name, "loaded on first use (evtele._jit)")

        def first_use(attr: str, name: str = name) -> Any:
            return getattr(_load_cython_linalg(name, folder), attr)

        stand_in.__getattr__ = first_use  # type: ignore[method-assign]
        stand_in._evtele_stand_in = True  # type: ignore[attr-defined]
        sys.modules[name] = stand_in
    sys.meta_path.insert(0, _AttachCythonLinalg())


class _NoMaskedArray:
    """No array is an instance of it: what ``numpy.ma.MaskedArray`` is to every array
    while ``numpy.ma`` has not been imported (its module defines the class)."""


class _NumpyBeforeMa:
    """``numpy`` as numba's ``typeof`` of an array reads it, with ``ma.MaskedArray``
    answered by :class:`_NoMaskedArray` instead of importing ``numpy.ma``."""

    ma = types.SimpleNamespace(MaskedArray=_NoMaskedArray)

    def __getattr__(self, name: str) -> Any:
        import numpy

        return getattr(numpy, name)


def _typeof_arrays_without_numpy_ma() -> None:
    """numba's ``typeof`` of an array asks whether it is a ``numpy.ma.MaskedArray``,
    which imports ``numpy.ma`` (0.01 s of a fresh ``evtele run``, at the first
    kernel call) though no masked array can exist before it is imported. The
    same function (numba's code object) runs with :class:`_NumpyBeforeMa` as its
    ``np`` until ``numpy.ma`` is imported, numba's own from then on."""
    from numba.core.typing import typeof as typeof_module

    numpy = sys.modules["numpy"]
    numbas = typeof_module.typeof_impl.dispatch(numpy.ndarray)
    if getattr(numbas, "__globals__", {}).get("np") is not numpy:
        return  # not numba's function as known here
    before_ma = types.FunctionType(
        numbas.__code__,
        {**numbas.__globals__, "np": _NumpyBeforeMa()},
        numbas.__name__,
        numbas.__defaults__,
        numbas.__closure__,
    )

    def typeof_ndarray(val: Any, c: Any) -> Any:
        if "numpy.ma" in sys.modules:
            return numbas(val, c)
        return before_ma(val, c)

    typeof_module.typeof_impl.register(numpy.ndarray, typeof_ndarray)


if fast_load_enabled():
    _defer_scipy_linalg()  # numba has imported scipy (its version check)
    _typeof_arrays_without_numpy_ma()


#: ELF64 little-endian: ``e_shoff``, then ``e_shentsize`` and ``e_shnum``; a section
#: header; a symbol. ``SHT_SYMTAB``; symbol types NOTYPE, OBJECT, FUNC; ``SHN_UNDEF``.
_ELF_SHOFF = struct.Struct("<Q")
_ELF_SHNUM = struct.Struct("<HH")
_ELF_SECTION = struct.Struct("<IIQQQQIIQQ")
_ELF_SYMBOL = struct.Struct("<IBBHQQ")
_SHT_SYMTAB = 2
_SYMBOL_TYPES = (0, 1, 2)
_SHN_UNDEF = 0


def elf_defined_symbols(obj: bytes) -> set[str] | None:
    """Names of the functions and variables that the ELF64 object ``obj`` defines
    (numba's machine code on Linux x86-64 and aarch64), or None for any other format.

    These are the names numba registers for a loaded library: the functions and
    global variables that its LLVM module defines (not merely declares).
    """
    if obj[:4] != b"\x7fELF" or obj[4] != 2 or obj[5] != 1:  # ELFCLASS64, little-endian
        return None
    try:
        (shoff,) = _ELF_SHOFF.unpack_from(obj, 0x28)
        shentsize, shnum = _ELF_SHNUM.unpack_from(obj, 0x3A)
        sections = [_ELF_SECTION.unpack_from(obj, shoff + i * shentsize) for i in range(shnum)]
        names: set[str] = set()
        for _, sh_type, _, _, offset, size, link, _, _, entsize in sections:
            if sh_type != _SHT_SYMTAB:
                continue
            if entsize != _ELF_SYMBOL.size:
                return None
            strtab = sections[link][4]
            table = obj[offset : offset + size]
            for st_name, st_info, _, st_shndx, _, _ in _ELF_SYMBOL.iter_unpack(table):
                if st_shndx == _SHN_UNDEF or st_name == 0 or st_info & 0xF not in _SYMBOL_TYPES:
                    continue
                start = strtab + st_name
                names.add(obj[start : obj.index(b"\0", start)].decode())
        return names
    except (struct.error, ValueError, IndexError, UnicodeDecodeError):
        return None


class _LazyLinkingLibrary(JITCodeLibrary):
    """A library loaded from a cache entry's machine code whose bitcode is parsed
    only when a compilation links it into another library (numba parses it at load)."""

    _shared_bitcode: bytes | None = None

    def _get_module_for_linking(self) -> Any:
        if self._shared_module is None and self._shared_bitcode is not None:
            import llvmlite.binding as ll  # type: ignore[import-untyped]

            self._shared_module = ll.parse_bitcode(self._shared_bitcode)
            self._shared_bitcode = None
        return super()._get_module_for_linking()


def _unserialize_lazily(codegen: Any, serialized: tuple) -> Any:
    """numba's ``CPUCodeLibrary._unserialize`` for machine code, minus parsing the bitcode."""
    name, kind, data = serialized
    names = None
    if kind == "object" and codegen._library_class is JITCodeLibrary:
        names = elf_defined_symbols(data[0])
    if names is None:
        return codegen._library_class._unserialize(codegen, serialized)
    object_code, shared_bitcode = data
    lib = _LazyLinkingLibrary(codegen, name)
    lib.enable_object_caching()
    lib._set_compiled_object(object_code)
    lib._shared_bitcode = shared_bitcode
    lib._finalize_final_module()
    codegen._engine._defined_symbols |= names  # what numba reads from the parsed bitcode
    return lib


#: The runtime's machine code beside the kernels' cache entries; the name ends in
#: a digest of everything the code depends on (see :func:`_runtime_key`).
RUNTIME_CACHE_PREFIX = "evtele-numba-runtime-"


def _runtime_key(codegen: Any, ir_text: str) -> str:
    """The NRT module's IR, the LLVM target (triple, CPU, features), numba's and
    llvmlite's versions and every ``NUMBA_*`` setting: what its machine code is
    made from."""
    import hashlib

    import llvmlite

    parts = [numba.__version__, llvmlite.__version__, repr(codegen.magic_tuple()), ir_text]
    parts += sorted(f"{k}={v}" for k, v in os.environ.items() if k.startswith("NUMBA_"))
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:32]


def _read_runtime(path: str) -> tuple | None:
    import pickle

    try:
        with open(path, "rb") as f:
            state = pickle.load(f)
    except (OSError, pickle.UnpicklingError, EOFError, ValueError, TypeError):
        return None
    ok = (
        isinstance(state, tuple)
        and len(state) == 3
        and state[1] == "object"
        and isinstance(state[2], tuple)
        and len(state[2]) == 2
        and all(isinstance(b, bytes) for b in state[2])
        and elf_defined_symbols(state[2][0]) is not None
    )
    return state if ok else None


def _write_runtime(path: str, state: tuple) -> None:
    import pickle
    import tempfile

    try:
        fd, tmp = tempfile.mkstemp(prefix=os.path.basename(path) + ".", dir=os.path.dirname(path))
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # as numba's own cache files (mkstemp makes 0600)
        with os.fdopen(fd, "wb") as f:
            pickle.dump(state, f, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, path)
    except OSError:  # a read-only cache folder: compiled again next time
        pass


def _initialize_runtime(target_context: Any, cache_dir: str | None) -> None:
    """``rtsys.initialize(target_context)``, with the runtime's machine code cached.

    numba compiles its runtime's LLVM module (NRT: reference counting, the
    allocator's helpers) in every process, 0.02 s of a fresh ``evtele run``. The
    same steps here (the C helpers' symbols, then the module), except that the
    module's machine code is saved beside the kernels' cache entries and loaded
    from there as a kernel's is; numba's own ``initialize`` runs whenever that is
    not possible (no cache folder, other object format, numba's internals not as
    expected).
    """
    from numba.core.runtime import rtsys

    if getattr(rtsys, "_init", True):  # initialised, or not numba's runtime as known here
        return rtsys.initialize(target_context)
    try:
        from numba.core import config
        from numba.core.compiler_lock import global_compiler_lock
        from numba.core.runtime import _nrt_python as _nrt  # type: ignore[attr-defined]
        from numba.core.runtime import nrtdynmod
    except ImportError:
        return rtsys.initialize(target_context)
    codegen = target_context.codegen()
    if cache_dir is None or codegen._library_class is not JITCodeLibrary:
        return rtsys.initialize(target_context)
    with global_compiler_lock:
        if rtsys._init:
            return None
        import llvmlite.binding as ll  # type: ignore[import-untyped]

        if getattr(config, "NRT_STATS", 0):
            _nrt.memsys_enable_stats()
        for py_name, address in _nrt.c_helpers.items():  # as numba's initialize does
            ll.add_symbol(py_name if py_name.startswith("_") else "NRT_" + py_name, address)
        ir_mod, library = nrtdynmod.create_nrt_module(target_context)
        path = os.path.join(cache_dir, RUNTIME_CACHE_PREFIX + _runtime_key(codegen, str(ir_mod)))
        state = _read_runtime(path)
        if state is not None and state[0] == library.name:
            library = _unserialize_lazily(codegen, state)
        else:  # numba's compile_nrt_functions, keeping the machine code
            library.enable_object_caching()
            library.add_ir_module(ir_mod)
            library.finalize()
            _write_runtime(path, library.serialize_using_object_code())
        rtsys._library = library
        rtsys._init = True
    return None


def _load_without_refresh(self: Any, sig: Any, target_context: Any) -> Any:
    _initialize_runtime(target_context, getattr(self, "_cache_path", None))
    codegen = target_context.codegen()
    outermost = "unserialize_library" not in vars(codegen)
    if outermost:
        codegen.unserialize_library = types.MethodType(_unserialize_lazily, codegen)
    try:
        data = self._load_overload(sig, target_context)
    except Exception:  # noqa: BLE001 - numba's own path below reports what is wrong
        data = None
    finally:
        if outermost:
            del codegen.unserialize_library  # numba's own again
    if data is None:  # no entry for these types, or stale: numba's path (refresh, load)
        from numba.core import entrypoints

        entrypoints.init_all()  # what the dispatcher defers to here (see njit), before compiling
        return type(self).load_overload(self, sig, target_context)
    return data


def _extensions_when_compiling() -> None:
    """The dispatcher's hook before a call's compilation chain, deferred: numba runs
    every installed ``numba_extensions`` entry point there (0.01 s: it reads the
    entry points of every installed distribution), which loading machine code from
    the cache does not need; :func:`_load_without_refresh` runs them before numba's
    own path, which may compile."""


def njit(**options: Any) -> Callable[[Callable[..., Any]], Any]:
    """``numba.njit(**options)``; with ``cache=True`` the cache loads as the module says."""
    decorate = numba.njit(**options)
    if not options.get("cache") or not fast_load_enabled():
        return decorate

    def wrap(fn: Callable[..., Any]) -> Any:
        disp = decorate(fn)
        cache = getattr(disp, "_cache", None)
        if cache is not None and hasattr(cache, "_load_overload"):
            cache.load_overload = types.MethodType(_load_without_refresh, cache)
            disp._compilation_chain_init_hook = _extensions_when_compiling
        return disp

    return wrap
