"""Stage and terminal costs of the paper's finite-horizon objective (9).

A cost over the horizon ``k0 .. k_end`` is ::

    J = sum_{k=k0}^{k_end-1} g_k(x_k, u_k)  +  g_{k_end}(x_{k_end})

with stage cost ``g_k`` and terminal cost ``g_{k_end}``. The costs are exactly
the paper's: **no 1/2 factors and no scaling by the sampling time**. For the
arm of Sec. IV-B, :func:`paper_arm_cost` gives ``g_k = 1e-4 u^T u`` and
``g_{k+M}(x) = (x - x_g)^T diag(1e4, 1e4, 1e3, 1e3) (x - x_g)``.

Two kinds of cost exist:

- :class:`QuadraticCost`, built from weights; evaluated and differentiated in
  closed form and vectorised over the whole horizon.
- Any user class derived from :class:`Cost` that implements the value,
  gradient and Hessian per step (the four abstract methods). The batched
  methods the solver calls loop over those per-step methods by default; a
  subclass may override them with vectorised versions.

Steps ``k`` are absolute time indices, so a time-varying cost is evaluated
correctly when the operator replans over a shifted horizon.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from evtele.errors import ConfigError, DimensionError

__all__ = [
    "Cost",
    "StageDerivatives",
    "QuadraticCost",
    "paper_arm_cost",
]


@dataclass
class StageDerivatives:
    """Preallocated buffers for the cost derivatives along a horizon of ``T`` steps.

    ``lx [T, nx]``, ``lu [T, nu]``, ``lxx [T, nx, nx]``, ``luu [T, nu, nu]``,
    ``lux [T, nu, nx]`` are the stage cost's gradient and Hessian blocks at
    ``(x_t, u_t)``; ``vx [nx]``, ``vxx [nx, nx]`` the terminal cost's. The
    solver owns one instance per workspace; costs fill it in place.
    """

    lx: np.ndarray
    lu: np.ndarray
    lxx: np.ndarray
    luu: np.ndarray
    lux: np.ndarray
    vx: np.ndarray
    vxx: np.ndarray

    @classmethod
    def zeros(cls, T: int, nx: int, nu: int) -> StageDerivatives:
        return cls(
            lx=np.zeros((T, nx)),
            lu=np.zeros((T, nu)),
            lxx=np.zeros((T, nx, nx)),
            luu=np.zeros((T, nu, nu)),
            lux=np.zeros((T, nu, nx)),
            vx=np.zeros(nx),
            vxx=np.zeros((nx, nx)),
        )

    @property
    def capacity(self) -> int:
        return int(self.lx.shape[0])

    def head(self, T: int) -> StageDerivatives:
        """Views on the first ``T`` steps (no copy), sharing the terminal buffers."""
        return StageDerivatives(
            self.lx[:T], self.lu[:T], self.lxx[:T], self.luu[:T], self.lux[:T], self.vx, self.vxx
        )


class Cost(ABC):
    """Stage cost ``g_k(x, u)`` and terminal cost ``g_{k_end}(x)`` of eq. (9).

    Subclass it to use any twice-differentiable cost: implement :meth:`stage`,
    :meth:`terminal`, :meth:`stage_derivatives` and :meth:`terminal_derivatives`.
    Hessians must be symmetric; the solver needs ``luu`` (plus the dynamics
    term) to be positive definite after its regularisation.
    """

    nx: int
    nu: int

    # ------------------------------------------------------------ per step
    @abstractmethod
    def stage(self, k: int, x: np.ndarray, u: np.ndarray) -> float:
        """``g_k(x [nx], u [nu])``."""

    @abstractmethod
    def terminal(self, k: int, x: np.ndarray) -> float:
        """``g_k(x [nx])`` for the terminal step ``k``."""

    @abstractmethod
    def stage_derivatives(
        self, k: int, x: np.ndarray, u: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(lx [nx], lu [nu], lxx [nx, nx], luu [nu, nu], lux [nu, nx])`` at step ``k``."""

    @abstractmethod
    def terminal_derivatives(self, k: int, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(vx [nx], vxx [nx, nx])`` of the terminal cost at step ``k``."""

    # ------------------------------------------------------------- batched
    def stage_batch(self, k0: int, xs: np.ndarray, us: np.ndarray) -> np.ndarray:
        """``[T]`` stage costs ``g_{k0+t}(xs[t], us[t])`` for ``xs [T, nx]``, ``us [T, nu]``."""
        return np.array([self.stage(k0 + t, xs[t], us[t]) for t in range(us.shape[0])])

    def derivatives_batch(
        self, k0: int, xs: np.ndarray, us: np.ndarray, out: StageDerivatives
    ) -> None:
        """Fill ``out`` with the derivatives along ``xs [T+1, nx]``, ``us [T, nu]``.

        Stage terms at ``t = 0..T-1`` (step ``k0 + t``), terminal at ``xs[T]``
        (step ``k0 + T``).
        """
        T = us.shape[0]
        for t in range(T):
            lx, lu, lxx, luu, lux = self.stage_derivatives(k0 + t, xs[t], us[t])
            out.lx[t] = lx
            out.lu[t] = lu
            out.lxx[t] = lxx
            out.luu[t] = luu
            out.lux[t] = lux
        vx, vxx = self.terminal_derivatives(k0 + T, xs[T])
        out.vx[:] = vx
        out.vxx[:] = vxx

    def total(self, k0: int, xs: np.ndarray, us: np.ndarray) -> float:
        """``J`` of eq. (9) along ``xs [T+1, nx]``, ``us [T, nu]`` starting at step ``k0``."""
        T = us.shape[0]
        stage = float(np.sum(self.stage_batch(k0, xs[:T], us))) if T else 0.0
        return stage + float(self.terminal(k0 + T, xs[T]))


def _weight_matrix(w: np.ndarray | list[float] | float, n: int, name: str) -> np.ndarray:
    """A symmetric positive semidefinite ``[n, n]`` weight from a scalar, a diagonal or a matrix."""
    a = np.asarray(w, dtype=float)
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.ndim == 1:
        if a.shape != (n,):
            raise DimensionError(f"{name} has shape {a.shape}; give a scalar, ({n},) or ({n}, {n})")
        if not np.all(np.isfinite(a)):
            raise ConfigError(f"{name} has non-finite entries {a.tolist()}; weights must be finite")
        if np.any(a < 0):
            raise ConfigError(f"{name}={a.tolist()} has negative weights; weights must be >= 0")
        return np.diag(a)
    if a.shape != (n, n):
        raise DimensionError(f"{name} has shape {a.shape}; give a scalar, ({n},) or ({n}, {n})")
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{name} has non-finite entries; weights must be finite")
    if not np.allclose(a, a.T, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(a).max())):
        raise ConfigError(f"{name} is not symmetric; give a symmetric weight matrix")
    a = 0.5 * (a + a.T)
    eig_min = float(np.linalg.eigvalsh(a).min()) if n else 0.0
    if eig_min < -1e-12 * max(1.0, np.abs(a).max()):
        raise ConfigError(
            f"{name} has a negative eigenvalue ({eig_min:.3g}); weights must be positive "
            f"semidefinite"
        )
    return a


class QuadraticCost(Cost):
    """Quadratic stage and terminal cost from weights, exactly as in eq. (9)::

        g_k(x, u)   = (x - x_ref)^T Q (x - x_ref) + (u - u_ref)^T R (u - u_ref)
        g_end(x)    = (x - x_ref)^T Qf (x - x_ref)

    No 1/2 factors, no ``ts_s`` scaling. ``Q [nx, nx]``, ``R [nu, nu]``,
    ``Qf [nx, nx]`` may be given as scalars, diagonals or symmetric positive
    semidefinite matrices; ``x_ref [nx]`` (the goal ``x_g``) and
    ``u_ref [nu]`` (default 0). Everything is vectorised over the horizon.
    """

    def __init__(
        self,
        Q: np.ndarray | list[float] | float,
        R: np.ndarray | list[float] | float,
        Qf: np.ndarray | list[float] | float,
        x_ref: np.ndarray | list[float],
        u_ref: np.ndarray | list[float] | None = None,
    ) -> None:
        x_ref_a = np.asarray(x_ref, dtype=float)
        if x_ref_a.ndim != 1 or x_ref_a.size == 0:
            raise DimensionError(f"x_ref has shape {x_ref_a.shape}; give the goal state as (nx,)")
        nx = x_ref_a.shape[0]
        R_a = np.asarray(R, dtype=float)
        if u_ref is not None:
            nu = int(np.asarray(u_ref).shape[0]) if np.asarray(u_ref).ndim == 1 else -1
        elif R_a.ndim >= 1:
            nu = int(R_a.shape[0])
        else:
            raise DimensionError(
                "R is a scalar and u_ref is not given; give R as (nu,) or pass u_ref"
            )
        if nu <= 0:
            raise DimensionError(f"u_ref has shape {np.asarray(u_ref).shape}; give it as (nu,)")
        self.nx, self.nu = nx, nu
        self.Q = _weight_matrix(Q, nx, "Q")
        self.R = _weight_matrix(R, nu, "R")
        self.Qf = _weight_matrix(Qf, nx, "Qf")
        self.x_ref = x_ref_a.copy()
        self.u_ref = np.zeros(nu) if u_ref is None else np.asarray(u_ref, dtype=float).copy()
        if not (np.all(np.isfinite(self.x_ref)) and np.all(np.isfinite(self.u_ref))):
            raise ConfigError("x_ref and u_ref must be finite")
        for a in (self.Q, self.R, self.Qf, self.x_ref, self.u_ref):
            a.setflags(write=False)
        self._Q_zero = not np.any(self.Q)
        self._Q_diag = np.diag(self.Q) if _is_diagonal(self.Q) else None
        self._R_diag = np.diag(self.R) if _is_diagonal(self.R) else None

    def __repr__(self) -> str:
        return f"QuadraticCost(nx={self.nx}, nu={self.nu})"

    # ------------------------------------------------------------ per step
    def stage(self, k: int, x: np.ndarray, u: np.ndarray) -> float:
        dx = x - self.x_ref
        du = u - self.u_ref
        return float(dx @ self.Q @ dx + du @ self.R @ du)

    def terminal(self, k: int, x: np.ndarray) -> float:
        dx = x - self.x_ref
        return float(dx @ self.Qf @ dx)

    def stage_derivatives(
        self, k: int, x: np.ndarray, u: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return (
            2.0 * self.Q @ (x - self.x_ref),
            2.0 * self.R @ (u - self.u_ref),
            2.0 * self.Q,
            2.0 * self.R,
            np.zeros((self.nu, self.nx)),
        )

    def terminal_derivatives(self, k: int, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return 2.0 * self.Qf @ (x - self.x_ref), 2.0 * self.Qf

    # ------------------------------------------------------------- batched
    def stage_batch(self, k0: int, xs: np.ndarray, us: np.ndarray) -> np.ndarray:
        du = us - self.u_ref
        if self._R_diag is not None:
            out = (du * du) @ self._R_diag
        else:
            out = np.einsum("ti,ij,tj->t", du, self.R, du)
        if not self._Q_zero:
            dx = xs - self.x_ref
            if self._Q_diag is not None:
                out += (dx * dx) @ self._Q_diag
            else:
                out += np.einsum("ti,ij,tj->t", dx, self.Q, dx)
        return out

    def derivatives_batch(
        self, k0: int, xs: np.ndarray, us: np.ndarray, out: StageDerivatives
    ) -> None:
        T = us.shape[0]
        np.subtract(us, self.u_ref, out=out.lu)
        np.matmul(out.lu, 2.0 * self.R, out=out.lu)
        if self._Q_zero:
            out.lx.fill(0.0)
        else:
            np.subtract(xs[:T], self.x_ref, out=out.lx)
            np.matmul(out.lx, 2.0 * self.Q, out=out.lx)
        # Constant Hessians; refilling them costs ~30 us at T = 2000 and keeps
        # the buffers correct whoever wrote them last.
        out.lxx[:] = 2.0 * self.Q
        out.luu[:] = 2.0 * self.R
        out.lux.fill(0.0)
        np.matmul(2.0 * self.Qf, xs[T] - self.x_ref, out=out.vx)
        np.multiply(self.Qf, 2.0, out=out.vxx)


def _is_diagonal(a: np.ndarray) -> bool:
    return bool(np.all(a == np.diag(np.diag(a))))


def paper_arm_cost(
    x_goal: np.ndarray | list[float],
    *,
    u_weight: float = 1e-4,
    terminal_weights: np.ndarray | list[float] | None = None,
) -> QuadraticCost:
    """The cost of the paper's Sec. IV-B for a robot with ``nx = 2 nq`` (eq. (9)).

    ``g_k = u_weight * u^T u`` and ``g_{k+M}(x) = (x - x_g)^T diag(w) (x - x_g)``
    with ``w = terminal_weights`` (default ``1e4`` on positions, ``1e3`` on
    velocities, i.e. ``diag(1e4, 1e4, 1e3, 1e3)`` for the two-link arm).
    """
    xg = np.asarray(x_goal, dtype=float)
    if xg.ndim != 1 or xg.size % 2:
        raise DimensionError(f"x_goal has shape {xg.shape}; give (q, v) as (2 nq,)")
    n = xg.size // 2
    if terminal_weights is None:
        terminal_weights = np.concatenate([np.full(n, 1e4), np.full(n, 1e3)])
    if not (np.isfinite(u_weight) and u_weight >= 0):
        raise ConfigError(f"u_weight={u_weight!r} must be a finite weight >= 0")
    return QuadraticCost(Q=0.0, R=np.full(n, float(u_weight)), Qf=terminal_weights, x_ref=xg)
