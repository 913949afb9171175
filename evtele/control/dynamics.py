"""Closed-loop rollouts of the nominal model and their linearisation.

The controller needs one operation many times: run the deterministic model
``x_{t+1} = f(x_t, u_t)`` of eq. (1) (no noise) under an affine policy
``u_t = clip(F_t x_t + r_t, u_min, u_max)`` (eq. (10)), optionally with the
Jacobians ``Fx[t] = df/dx``, ``Fu[t] = df/du`` at every knot. The iLQG line
search, the initial rollout of a warm start and the policy cost ``J_pi`` are
all this operation.

:class:`TrajectoryDynamics` is the stateless-model / preallocated-data pair:
it holds one Pinocchio ``Data`` and the views it needs, and writes into
arrays the caller owns. For a :class:`~evtele.robot.RobotModel` with the
semi-implicit Euler integrator it calls Pinocchio directly (``aba`` or
``computeABADerivatives``, whose outputs are read in place through views
taken once) and does the integration and the policy in one compiled kernel
per knot. Any other model with ``step(x, u)`` and ``step_derivatives(x, u)``
(the RK4 integrator, a linear test system) goes through a plain loop over
those methods: correct, slower.
"""

from __future__ import annotations

import threading
import weakref
from typing import Any, Protocol

import numpy as np
import pinocchio as pin

from evtele.control import _kernels as kern

__all__ = ["DynamicsModel", "TrajectoryDynamics", "trajectory_dynamics"]


class DynamicsModel(Protocol):
    """What the controller needs from a robot (see ``docs/CONTRACTS.md``)."""

    @property
    def nx(self) -> int: ...

    @property
    def nu(self) -> int: ...

    @property
    def ts_s(self) -> float: ...

    @property
    def u_min(self) -> np.ndarray: ...

    @property
    def u_max(self) -> np.ndarray: ...

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray: ...

    def step_derivatives(
        self, x: np.ndarray, u: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


def _is_fast_pin_euler(robot: Any) -> bool:
    return (
        getattr(robot, "integrator", None) == "euler"
        and isinstance(getattr(robot, "model", None), pin.Model)
        and getattr(robot, "nq", -1) == getattr(robot, "nv", -2)
        and getattr(robot, "friction", None) is None  # friction: through step/step_derivatives
    )


class TrajectoryDynamics:
    """Rollout and linearisation workspace for one robot (not thread-safe: one per thread).

    ``rollout`` and ``linearize`` write into caller-owned arrays; nothing is
    allocated per knot.
    """

    def __init__(self, robot: DynamicsModel) -> None:
        # a weak reference: trajectory_dynamics() caches this object in a dictionary keyed
        # weakly by ``robot``, and a strong one here would keep every robot (and its meshes)
        # of every episode alive for the life of the process
        self.robot = weakref.proxy(robot)
        self.nx = int(robot.nx)
        self.nu = int(robot.nu)
        self.dt = float(robot.ts_s)
        lo = np.asarray(robot.u_min, dtype=float)
        hi = np.asarray(robot.u_max, dtype=float)
        self.lohi = np.ascontiguousarray(np.stack([lo, hi]))
        self.has_limits = bool(np.any(np.isfinite(self.lohi)))
        self.fast = _is_fast_pin_euler(robot)
        if self.fast:
            self._model = robot.model  # type: ignore[attr-defined]
            self._data = self._model.createData()
            # Views on the Data's own buffers: they stay valid and are
            # refreshed in place by every aba / computeABADerivatives call.
            self._ddq = self._data.ddq
            self._da_dq = self._data.ddq_dq
            self._da_dv = self._data.ddq_dv
            self._minv = self._data.Minv
            self.nq = int(robot.nq)  # type: ignore[attr-defined]
        self._view_cache: dict[tuple[Any, ...], tuple[Any, ...]] = {}
        self._tab_const: np.ndarray | None = None
        self._tab_scalars = np.zeros(2)  # [dt, gap scale] read by kern.euler_knot
        self._scratch: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        self._native_loop: Any = None  # the C++ loop, False: none, None: not looked up yet

    # -------------------------------------------------------------- helpers
    def _views(
        self, xs: np.ndarray, us: np.ndarray
    ) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
        """Per-knot views ``q_t, v_t, u_t`` of ``xs``, ``us``, built once per buffer.

        Slicing ``xs[t, :nq]`` inside the loop would cost a view object per knot;
        the lists are cached by buffer address (a view on the first rows of a
        cached buffer reuses its lists). The cache keeps the buffers alive, so an
        address cannot be reused by another array while it is cached.
        """
        T = us.shape[0]
        key = (
            xs.__array_interface__["data"][0],
            us.__array_interface__["data"][0],
            xs.strides,
            us.strides,
        )
        entry = self._view_cache.get(key)
        if entry is None or len(entry[2]) < T:
            nq = self.nq
            qv = [xs[t, :nq] for t in range(T)]
            vv = [xs[t, nq:] for t in range(T)]
            uv = [us[t] for t in range(T)]
            if len(self._view_cache) >= 8:
                self._view_cache.clear()
            entry = (qv, vv, uv, xs, us)
            self._view_cache[key] = entry
        return entry[0], entry[1], entry[2]

    def scratch(self, T: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Reusable buffers ``xs [T+1, nx]``, ``us [T, nu]``, ``F [T, nu, nx]``, ``r [T, nu]``.

        Views on arrays that grow when a longer horizon is asked for; valid
        until the next call. For :func:`~evtele.control.policies.policy_cost`.
        """
        if self._scratch is None or self._scratch[1].shape[0] < T:
            cap = max(T, 1)
            self._scratch = (
                np.zeros((cap + 1, self.nx)),
                np.zeros((cap, self.nu)),
                np.zeros((cap, self.nu, self.nx)),
                np.zeros((cap, self.nu)),
            )
        xs, us, F, r = self._scratch
        return xs[: T + 1], us[:T], F[:T], r[:T]

    def _table(
        self,
        xs: np.ndarray,
        us: np.ndarray,
        F: np.ndarray | None,
        r: np.ndarray | None,
        Fx: np.ndarray | None,
        Fu: np.ndarray | None,
        gaps: np.ndarray | None,
        c: float,
    ) -> np.ndarray | None:
        """The table of :func:`~evtele.control._kernels.euler_knot` for one rollout.

        ``None`` when an array is not C-contiguous float64 of at least the
        needed rows, or an output is read-only (the caller then uses the
        per-array kernels). The table
        holds raw addresses: it is valid while the caller holds the arrays,
        i.e. during the one rollout it is built for.
        """
        T, nx, nu = us.shape[0], self.nx, self.nu
        jac = Fx is not None and Fu is not None
        # (array, rows needed, shape of a row, written by the kernel)
        arrays: list[tuple[np.ndarray, int, tuple[int, ...], bool]] = [
            (xs, T + 1, (nx,), True),
            (us, T, (nu,), True),
        ]
        if F is not None and r is not None:
            arrays += [(F, T, (nu, nx), False), (r, T, (nu,), False)]
        if jac:
            arrays += [(Fx, T, (nx, nx), True), (Fu, T, (nx, nu), True)]  # type: ignore[list-item]
        if gaps is not None:
            arrays.append((gaps, T + 1, (nx,), False))
        for a, rows, row, written in arrays:
            if (
                a.dtype != np.float64
                or not a.flags.c_contiguous
                or a.shape[1:] != row
                or a.shape[0] < rows
                # the kernel writes through addresses, which bypasses numpy's read-only flag
                or (written and not a.flags.writeable)
            ):
                return None
        if self._tab_const is None:
            pin_bufs = (self._ddq, self._da_dq, self._da_dv, self._minv, self.lohi)
            if not all(b.dtype == np.float64 and b.flags.c_contiguous for b in pin_bufs):
                self._tab_const = np.zeros(0, dtype=np.int64)  # never use the table
            else:
                self._tab_const = np.zeros(kern.TAB_SIZE, dtype=np.int64)
        if self._tab_const.size == 0:
            return None
        tab = self._tab_const.copy()
        sc = self._tab_scalars
        sc[0], sc[1] = self.dt, c
        addr = _address
        tab[kern.TAB_XS], tab[kern.TAB_US] = addr(xs), addr(us)
        tab[kern.TAB_F], tab[kern.TAB_R] = addr(F), addr(r)
        tab[kern.TAB_LOHI], tab[kern.TAB_DDQ] = addr(self.lohi), addr(self._ddq)
        tab[kern.TAB_DQ], tab[kern.TAB_DV] = addr(self._da_dq), addr(self._da_dv)
        tab[kern.TAB_MINV], tab[kern.TAB_SCALARS] = addr(self._minv), addr(sc)
        if jac:
            tab[kern.TAB_FX], tab[kern.TAB_FU] = addr(Fx), addr(Fu)
        if gaps is not None:
            tab[kern.TAB_GAPS] = addr(gaps)
        tab[kern.TAB_T], tab[kern.TAB_NX], tab[kern.TAB_NU] = T, nx, nu
        tab[kern.TAB_NV], tab[kern.TAB_CLIP] = self._ddq.shape[0], int(self.has_limits)
        return tab

    # -------------------------------------------------------------- rollout
    def rollout(
        self,
        x0: np.ndarray,
        F: np.ndarray,
        r: np.ndarray,
        xs: np.ndarray,
        us: np.ndarray,
        Fx: np.ndarray | None = None,
        Fu: np.ndarray | None = None,
        gaps: np.ndarray | None = None,
        gap_scale: float = 0.0,
    ) -> bool:
        """Closed-loop rollout ``u_t = clip(F[t] x_t + r[t])``, ``x_{t+1} = f(x_t, u_t)``.

        ``x0 [nx]``; ``F [T, nu, nx]``, ``r [T, nu]``; outputs ``xs [T+1, nx]``,
        ``us [T, nu]`` and, if given, ``Fx [T, nx, nx]``, ``Fu [T, nx, nu]`` (the
        Jacobians at ``(xs[t], us[t])``). All arrays C-contiguous float64.
        With ``gaps [T+1, nx]`` the rollout keeps a fraction of them open,
        ``x_{t+1} = f(x_t, u_t) - gap_scale * gaps[t+1]`` (the forward pass of
        multiple shooting, FDDP). Returns False if the trajectory left the
        finite numbers (diverged).
        """
        T = us.shape[0]
        xs[0] = x0
        clip = self.has_limits
        if T == 0:
            return bool(np.all(np.isfinite(xs[0])))
        if gaps is not None and gap_scale != 0.0:
            return self._rollout_gaps(F, r, xs, us, Fx, Fu, gaps, float(gap_scale))
        if not self.fast:
            return self._rollout_generic(F, r, xs, us, Fx, Fu)
        kern.affine_input(0, xs, us, F, r, self.lohi, clip)
        m, d, dt, lohi = self._model, self._data, self.dt, self.lohi
        tab = self._table(xs, us, F, r, Fx, Fu, None, 0.0)
        if tab is not None:
            self._knots(T, xs, us, tab, Fx is not None and Fu is not None)
            return bool(np.all(np.isfinite(xs[T])))
        qv, vv, uv = self._views(xs, us)
        ddq = self._ddq
        if Fx is None or Fu is None:
            aba = pin.aba
            post = _entry(kern.euler_post, 0, xs, us, F, r, lohi, dt, clip, ddq)
            for t in range(T):
                aba(m, d, qv[t], vv[t], uv[t])
                post(t, xs, us, F, r, lohi, dt, clip, ddq)
        else:
            cad = pin.computeABADerivatives
            dq, dv, minv = self._da_dq, self._da_dv, self._minv
            post_jac = _entry(
                kern.euler_post_jac, 0, xs, us, F, r, lohi, dt, clip, ddq, dq, dv, minv, Fx, Fu
            )
            for t in range(T):
                cad(m, d, qv[t], vv[t], uv[t])
                post_jac(t, xs, us, F, r, lohi, dt, clip, ddq, dq, dv, minv, Fx, Fu)
        return bool(np.all(np.isfinite(xs[T])))

    def _rollout_gaps(
        self,
        F: np.ndarray,
        r: np.ndarray,
        xs: np.ndarray,
        us: np.ndarray,
        Fx: np.ndarray | None,
        Fu: np.ndarray | None,
        gaps: np.ndarray,
        c: float,
    ) -> bool:
        """:meth:`rollout` with ``x_{t+1} = f(x_t, u_t) - c gaps[t+1]``."""
        T = us.shape[0]
        clip = self.has_limits
        if not self.fast:
            robot, lo, hi = self.robot, self.lohi[0], self.lohi[1]
            with np.errstate(all="ignore"):
                for t in range(T):
                    u = F[t] @ xs[t] + r[t]
                    if clip:
                        u = np.minimum(np.maximum(u, lo), hi)
                    us[t] = u
                    if Fx is None or Fu is None:
                        xn = robot.step(xs[t], us[t])
                    else:
                        xn, Fx[t], Fu[t] = robot.step_derivatives(xs[t], us[t])
                    xs[t + 1] = xn - c * gaps[t + 1]
                    if not np.all(np.isfinite(xs[t + 1])):
                        xs[t + 1 :] = np.nan
                        return False
            return True
        kern.affine_input(0, xs, us, F, r, self.lohi, clip)
        m, d, dt, lohi = self._model, self._data, self.dt, self.lohi
        tab = self._table(xs, us, F, r, Fx, Fu, gaps, c)
        if tab is not None:
            self._knots(T, xs, us, tab, Fx is not None and Fu is not None)
            return bool(np.all(np.isfinite(xs[T])))
        qv, vv, uv = self._views(xs, us)
        ddq = self._ddq
        if Fx is None or Fu is None:
            aba, post = pin.aba, kern.euler_post_gap
            for t in range(T):
                aba(m, d, qv[t], vv[t], uv[t])
                post(t, xs, us, F, r, lohi, dt, clip, ddq, gaps, c)
        else:
            cad, post_jac = pin.computeABADerivatives, kern.euler_post_jac_gap
            dq, dv, minv = self._da_dq, self._da_dv, self._minv
            for t in range(T):
                cad(m, d, qv[t], vv[t], uv[t])
                post_jac(t, xs, us, F, r, lohi, dt, clip, ddq, dq, dv, minv, Fx, Fu, gaps, c)
        return bool(np.all(np.isfinite(xs[T])))

    def _knots(
        self,
        T: int,
        xs: np.ndarray,
        us: np.ndarray,
        tab: np.ndarray,
        jac: bool,
    ) -> None:
        """Knots ``0 .. T-1`` of a table rollout: Pinocchio at ``(q_t, v_t, u_t)``, then
        :func:`~evtele.control._kernels.euler_knot` (it writes ``u_{t+1}``, ``x_{t+1}``).

        In one call of the C++ loop of :mod:`evtele.native` when it is available
        (the same numbers), else from Python (only that needs the per-knot views).
        """
        loop = self._native()
        if loop is not None:
            try:
                loop(
                    self._model,
                    self._data,
                    T,
                    self.nq,
                    self._ddq.shape[0],
                    self.nx,
                    self.nu,
                    _address(xs),
                    _address(us),
                    _address(tab),
                    jac,
                )
                return
            except (TypeError, ValueError):
                # it checks its arguments before it computes anything (a Data whose
                # buffers it does not see where the table has them, say): the Python loop
                self._native_loop = False
        m, d = self._model, self._data
        qv, vv, uv = self._views(xs, us)
        knot = _entry_point(kern.euler_knot)
        step = pin.computeABADerivatives if jac else pin.aba
        for t in range(T):
            step(m, d, qv[t], vv[t], uv[t])
            knot(t, tab)

    def _native(self) -> Any:
        """The C++ loop of :mod:`evtele.native` for this robot, or None (the Python loop)."""
        if self._native_loop is None:
            self._native_loop = False
            if self.nu == self._ddq.shape[0]:  # the loop passes u as the joint torques
                from evtele import native

                loop = native.rollout_loop()
                if loop is not None:
                    self._native_loop = loop
        return None if self._native_loop is False else self._native_loop

    def defects(self, xs: np.ndarray, us: np.ndarray, gaps: np.ndarray) -> bool:
        """``gaps[t+1] = f(xs[t], us[t]) - xs[t+1]``, ``gaps[0] = 0`` (a multiple-shooting guess).

        ``xs [T+1, nx]``, ``us [T, nu]``, ``gaps [T+1, nx]``. Returns False if a
        step leaves the finite numbers.
        """
        gaps[0] = 0.0
        robot = self.robot
        with np.errstate(all="ignore"):
            for t in range(us.shape[0]):
                gaps[t + 1] = robot.step(xs[t], us[t]) - xs[t + 1]
        return bool(np.all(np.isfinite(gaps)))

    def _rollout_generic(
        self,
        F: np.ndarray,
        r: np.ndarray,
        xs: np.ndarray,
        us: np.ndarray,
        Fx: np.ndarray | None,
        Fu: np.ndarray | None,
    ) -> bool:
        robot, lo, hi = self.robot, self.lohi[0], self.lohi[1]
        with np.errstate(all="ignore"):
            for t in range(us.shape[0]):
                u = F[t] @ xs[t] + r[t]
                if self.has_limits:
                    u = np.minimum(np.maximum(u, lo), hi)
                us[t] = u
                if Fx is None or Fu is None:
                    xs[t + 1] = robot.step(xs[t], us[t])
                else:
                    xs[t + 1], Fx[t], Fu[t] = robot.step_derivatives(xs[t], us[t])
                if not np.all(np.isfinite(xs[t + 1])):
                    xs[t + 1 :] = np.nan
                    return False
        return True

    def linearize(self, xs: np.ndarray, us: np.ndarray, Fx: np.ndarray, Fu: np.ndarray) -> None:
        """Jacobians ``Fx [T, nx, nx]``, ``Fu [T, nx, nu]`` along ``xs [T+1, nx]``, ``us [T, nu]``.

        Equal to :meth:`RobotModel.step_derivatives` at every knot, without its
        per-call allocations.
        """
        T = us.shape[0]
        if not self.fast:
            for t in range(T):
                _, Fx[t], Fu[t] = self.robot.step_derivatives(xs[t], us[t])
            return
        qv, vv, uv = self._views(xs, us)
        m, d, dt = self._model, self._data, self.dt
        cad = pin.computeABADerivatives
        dq, dv, minv = self._da_dq, self._da_dv, self._minv
        tab = self._table(xs, us, None, None, Fx, Fu, None, 0.0)
        if tab is not None:
            knot = _entry_point(kern.euler_knot_jac)
            for t in range(T):
                cad(m, d, qv[t], vv[t], uv[t])
                knot(t, tab)
            return
        jac = _entry(kern.euler_jacobians, 0, dt, dq, dv, minv, Fx, Fu)
        for t in range(T):
            cad(m, d, qv[t], vv[t], uv[t])
            jac(t, dt, dq, dv, minv, Fx, Fu)


def _entry(kernel: Any, *args: Any) -> Any:
    """The compiled entry point of numba dispatcher ``kernel`` for the exact types of
    ``args``, else ``kernel`` itself.

    A rollout calls its per-knot kernel thousands of times with arguments of the
    same types; the entry point runs the same machine code without numba's
    per-call resolution of the types (about a third of the call's cost here).
    """
    try:
        from numba import typeof

        cres = kernel.overloads.get(tuple(typeof(a) for a in args))  # type: ignore[no-untyped-call]
    except Exception:  # noqa: BLE001 - any doubt: the dispatcher
        return kernel
    return kernel if cres is None else cres.entry_point


def _address(a: np.ndarray | None) -> int:
    return 0 if a is None else int(a.__array_interface__["data"][0])


def _entry_point(kernel: Any) -> Any:
    """A numba kernel's compiled entry point once it has exactly one signature, else the kernel.

    Calling the entry point skips the dispatcher's type resolution (about
    100 ns of a 400 ns call); the table kernels are only ever called with
    ``(int, int64 array)``, so there is one signature. The first call of a
    process compiles (or loads) through the kernel itself.
    """
    sigs = kernel.signatures
    if len(sigs) != 1:
        return kernel
    ovl = getattr(kernel, "overloads", {}).get(sigs[0])
    return getattr(ovl, "entry_point", None) or kernel


_local = threading.local()


def trajectory_dynamics(robot: DynamicsModel) -> TrajectoryDynamics:
    """A :class:`TrajectoryDynamics` for ``robot``, cached per thread and per robot."""
    cache = getattr(_local, "cache", None)
    if cache is None:
        cache = weakref.WeakKeyDictionary()
        _local.cache = cache
    td = cache.get(robot)
    if td is None:
        td = TrajectoryDynamics(robot)
        cache[robot] = td
    return td
