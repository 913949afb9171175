"""A rollout's loop over knots, and the EKF's time update, in C++, built on first use and
cached (optional).

A nominal rollout of the Euler arm is one ``pinocchio.aba`` (or
``computeABADerivatives``) call and one compiled knot kernel per knot, from a
Python loop; the binding's conversion of its five arguments is about half of
each knot (0.96 of 1.23 us per plain knot on the arm, 1.6 of 2.1 us per knot
with Jacobians). :func:`rollout_loop` returns a function that runs the whole
loop in C++ (``pinloop.cpp``): per knot the same Pinocchio algorithm on the same
``Model``/``Data``, then the arithmetic of the knot kernel
:func:`~evtele.control._kernels.euler_knot` in the same order, read from the
same table of addresses, so every number is the same as the Python loop's
(tests/test_native.py compares them bit for bit on every shipped robot; a
change to that kernel must be made in ``pinloop.cpp`` too).

:func:`ekf_predict` is :class:`~evtele.estimation.ekf.ExtendedKalmanFilter`'s time
update of an Euler robot in one call (three per step: the robot's EKF, its copy of
the predictor, the operator's predictor): ``computeABADerivatives``, then
:func:`~evtele._linalg.ekf_time_update`'s arithmetic in its order, with ``Fx P``
through the BLAS ``dgemm`` that numba's matrix product calls (scipy's
``cython_blas``, with numba's arguments), so the beliefs are the kernel's bit for
bit (tests/test_native.py, every shipped robot).

:func:`backward_sweep` is iLQG's Riccati recursion
(:func:`~evtele.control._kernels.backward_sweep`, about 1.3 us a knot on the arm in
numba, a quarter of the loop's compiled work) with the box step of its knots, the
kernel's operations in its order (no FMA contraction, the same loops: only the
shipped robots' sizes are compile-time constants), so every number is the kernel's
(tests/test_native.py compares the bits on random inputs, box steps and gaps
included); 0.36 instead of 1.34 us a knot on the arm.

The extension is compiled with the system's C++ compiler against the
installed Pinocchio's headers and library (and Eigen's headers, the
``cmeel-eigen`` package), once per Pinocchio version and source, into
``evtele/native/__pycache__`` (or ``$XDG_CACHE_HOME/evtele`` if that is not
writable); about 15 s the first time, like numba's first compilation. Without a
compiler or headers, or with ``EVTELE_NATIVE=0`` in the environment, nothing is
built and the rollouts keep their Python loop (:func:`status` says why).
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["rollout_loop", "ekf_predict", "backward_sweep", "dgemm_capsule", "status"]

_SOURCE = Path(__file__).with_name("pinloop.cpp")
#: Pinocchio's interface definitions (its CMake targets') and ours.
_DEFINES = (
    "NDEBUG",
    "PINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION",
    "PINOCCHIO_WITH_COLLISION",
    "BOOST_MPL_LIMIT_LIST_SIZE=30",
    "BOOST_MPL_LIMIT_VECTOR_SIZE=30",
    "BOOST_MPL_CFG_NO_PREPROCESSED_HEADERS",
    "BOOST_FUSION_INVOKE_MAX_ARITY=12",
)
# no FMA contraction: the knot's arithmetic must round as numba's kernel does
_FLAGS = ("-O2", "-std=c++17", "-shared", "-fPIC", "-fvisibility=hidden", "-ffp-contract=off")

_lock = threading.Lock()
_state: dict[str, Any] = {}


def status() -> str:
    """Why the C++ loop is used or not (after the first :func:`rollout_loop`)."""
    return str(_state.get("status", "not tried yet"))


def _module() -> Any:
    """The loaded extension, or ``None`` when it cannot be built or loaded here."""
    if "mod" in _state:
        return _state["mod"]
    with _lock:
        if "mod" not in _state:
            mod = None
            if os.environ.get("EVTELE_NATIVE", "1") == "0":
                _state["status"] = "off (EVTELE_NATIVE=0)"
            else:
                try:
                    mod = _load()
                    _state["status"] = "on"
                except Exception as err:  # noqa: BLE001 - any failure: the Python loop
                    _state["status"] = f"off ({type(err).__name__}: {err})"
            _state["mod"] = mod
    return _state["mod"]


def rollout_loop() -> Callable[..., None] | None:
    """``f(model, data, T, nq, nv, nx, nu, xs_addr, us_addr, tab_addr, jac)``, or
    ``None`` when the extension cannot be built or loaded here."""
    mod = _module()
    return None if mod is None else mod.rollout  # type: ignore[no-any-return]


def ekf_predict() -> Callable[..., None] | None:
    """``f(model, data, dt, mean, P, u, Q, x_next, Fx, Fu, P_next, T, dgemm)``: the EKF's
    Euler time update (:func:`evtele._linalg.ekf_time_update` after Pinocchio's ABA
    derivatives) in one call, the same numbers; ``None`` without the extension.

    ``dgemm`` is :func:`dgemm_capsule`: ``Fx @ P`` goes through the BLAS routine numba's
    matmul calls, so the product rounds as in the compiled kernel."""
    mod = _module()
    if mod is None or dgemm_capsule() is None:
        return None
    return getattr(mod, "ekf_predict", None)


def backward_sweep() -> Callable[..., tuple[int, int]] | None:
    """iLQG's Riccati sweep :func:`evtele.control._kernels.backward_sweep` in C++
    (the same arguments and numbers), or ``None`` without the extension.

    It returns ``(code, t)`` as the kernel does, except the code
    ``evtele.control._kernels.SWEEP_ZERO_DIVISION`` (3): the kernel would have
    raised ``ZeroDivisionError`` at knot ``t`` (a box step of a Hessian with an
    infinite diagonal). It checks
    every array's type and shape before it computes and raises ``ValueError`` (or
    ``BufferError`` for a read-only or non-contiguous one) otherwise."""
    mod = _module()
    return None if mod is None else getattr(mod, "backward_sweep", None)


def dgemm_capsule() -> Any:
    """scipy's ``cython_blas`` dgemm (the one numba's ``@`` of two float64 matrices calls),
    or ``None``."""
    if "dgemm" not in _state:
        try:
            # the module alone if it is loaded (evtele._jit), not scipy.linalg's body
            cython_blas = importlib.import_module("scipy.linalg.cython_blas")
            _state["dgemm"] = cython_blas.__pyx_capi__["dgemm"]
        except Exception:  # noqa: BLE001 - no capsule: the numba kernel
            _state["dgemm"] = None
    return _state["dgemm"]


def _prefix() -> Path:
    import pinocchio

    # every cmeel package installs into one prefix next to site-packages' pinocchio
    here = Path(pinocchio.__file__).resolve()
    for parent in here.parents:
        cand = parent / "cmeel.prefix"
        if (cand / "include" / "pinocchio").is_dir():
            return cand
    raise FileNotFoundError("Pinocchio's headers (cmeel.prefix/include/pinocchio) not found")


def _build_inputs() -> tuple[list[str], str]:
    import pinocchio

    prefix = _prefix()
    eigen = prefix / "include" / "eigen3"
    if not (eigen / "Eigen" / "Core").is_file():
        raise FileNotFoundError(f"Eigen's headers not found in {eigen} (pip install cmeel-eigen)")
    cxx = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")
    if cxx is None:
        raise FileNotFoundError("no C++ compiler (c++ or g++, or $CXX)")
    lib = prefix / "lib"
    boost_python = f"boost_python{sys.version_info.major}{sys.version_info.minor}"
    argv = [
        cxx,
        *_FLAGS,
        *(f"-D{d}" for d in _DEFINES),
        f"-I{prefix / 'include'}",
        f"-I{eigen}",
        f"-I{sysconfig.get_paths()['include']}",
        str(_SOURCE),
        f"-L{lib}",
        f"-Wl,-rpath,{lib}",
        "-lpinocchio_default",
        f"-l{boost_python}",
    ]
    key = hashlib.sha256(
        "\0".join(
            [
                _SOURCE.read_text(),
                pinocchio.__version__,
                str(prefix),
                sysconfig.get_config_var("EXT_SUFFIX") or "",
                *argv[:-6],
            ]
        ).encode()
    ).hexdigest()[:16]
    return argv, key


def _cache_dirs() -> list[Path]:
    xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return [Path(__file__).with_name("__pycache__"), Path(xdg) / "evtele"]


def _load() -> Any:
    argv, key = _build_inputs()
    name = f"_pinloop-{key}{sysconfig.get_config_var('EXT_SUFFIX') or '.so'}"
    target = None
    for d in _cache_dirs():
        if (d / name).is_file():
            target = d / name
            break
    if target is None:
        target = _compile(argv, name)
    loader = importlib.machinery.ExtensionFileLoader("_pinloop", str(target))
    spec = importlib.util.spec_from_file_location("_pinloop", str(target), loader=loader)
    if spec is None:
        raise ImportError(f"cannot load {target}")
    mod = importlib.util.module_from_spec(spec)
    loader.exec_module(mod)
    return mod


def _compile(argv: list[str], name: str) -> Path:
    errors = []
    for d in _cache_dirs():
        try:
            d.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=".pinloop-", suffix=".so", dir=d)
        except OSError as err:
            errors.append(f"{d}: {err}")
            continue
        os.close(fd)
        try:
            out = subprocess.run([*argv, "-o", tmp], capture_output=True, text=True)
            if out.returncode != 0:
                raise RuntimeError(f"compiling {_SOURCE.name} failed: {out.stderr[-500:]}")
            os.replace(tmp, d / name)  # atomic: a concurrent build replaces it with the same
            return d / name
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    raise OSError("no writable cache folder: " + "; ".join(errors))
