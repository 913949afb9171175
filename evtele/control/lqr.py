"""Constant-gain LQR (eq. (8)) from scipy's discrete algebraic Riccati solver.

For ``x_{k+1} = A x_k + B u_k`` and the cost ``sum x^T Q x + u^T R u`` (the
paper's weights, no 1/2), the infinite-horizon optimal policy is
``u = F x`` with ::

    P = A^T P A - A^T P B (R + B^T P B)^-1 B^T P A + Q
    F = -(R + B^T P B)^-1 B^T P A

The gain does not depend on an overall scaling of the cost, so the 1/2
convention does not matter here. For a nonlinear robot, :func:`linearize_at`
gives ``(A, B)`` at an equilibrium; the policy is then
``u = u_e + F (x - x_e)``, i.e. ``r = u_e - F x_e``.
"""

from __future__ import annotations

import numpy as np

from evtele.control.dynamics import DynamicsModel
from evtele.errors import ConfigError, DimensionError, SolverError

__all__ = ["dare_gain", "linearize_at"]


def dare_gain(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """LQR gain ``F [nu, nx]`` and Riccati solution ``P [nx, nx]`` (eq. (8)).

    ``A [nx, nx]``, ``B [nx, nu]``, ``Q [nx, nx]`` symmetric positive
    semidefinite, ``R [nu, nu]`` symmetric positive definite. Raises
    :class:`~evtele.errors.SolverError` if the resulting ``A + B F`` is not
    stable (e.g. ``Q = 0`` on a marginally stable robot).
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    Q = np.asarray(Q, dtype=float)
    R = np.asarray(R, dtype=float)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise DimensionError(f"A has shape {A.shape}; it must be square [nx, nx]")
    nx = A.shape[0]
    if B.ndim != 2 or B.shape[0] != nx:
        raise DimensionError(f"B has shape {B.shape}; it must be [nx, nu] with nx={nx}")
    nu = B.shape[1]
    if Q.shape != (nx, nx):
        raise DimensionError(f"Q has shape {Q.shape}; it must be [{nx}, {nx}]")
    if R.shape != (nu, nu):
        raise DimensionError(f"R has shape {R.shape}; it must be [{nu}, {nu}]")
    if not np.allclose(Q, Q.T) or np.linalg.eigvalsh(0.5 * (Q + Q.T)).min() < -1e-12:
        raise ConfigError("Q must be symmetric positive semidefinite")
    if not np.allclose(R, R.T) or np.linalg.eigvalsh(0.5 * (R + R.T)).min() <= 0:
        raise ConfigError("R must be symmetric positive definite")
    try:
        import scipy.linalg  # here: 0.17 s to import, and most tasks never solve a DARE

        P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as err:
        raise SolverError(
            f"the discrete Riccati equation has no stabilising solution ({err}); check that "
            f"(A, B) is stabilisable and (A, Q) detectable"
        ) from err
    P = 0.5 * (P + P.T)
    F = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    rho = float(np.max(np.abs(np.linalg.eigvals(A + B @ F))))
    if not rho < 1.0:
        # scipy returns a solution of the equation that need not stabilise, e.g. P = 0 for Q = 0
        raise SolverError(
            f"the LQR gain does not stabilise the system (spectral radius {rho:.6g} >= 1); "
            f"give a Q that sees every unstable or marginal mode"
        )
    return F, P


def linearize_at(
    robot: DynamicsModel, x_e: np.ndarray, u_e: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(A [nx, nx], B [nx, nu], u_e [nu])``: the discrete model linearised at ``(x_e, u_e)``.

    Without ``u_e`` and for a robot with ``gravity_torque``, the equilibrium
    input is the gravity torque at ``q_e`` (exact for ``v_e = 0``); otherwise 0.
    """
    x_e = np.asarray(x_e, dtype=float)
    if x_e.shape != (robot.nx,):
        raise DimensionError(f"x_e has shape {x_e.shape}; the robot's state is ({robot.nx},)")
    if u_e is None:
        g = getattr(robot, "gravity_torque", None)
        nq = getattr(robot, "nq", None)
        u_e = g(x_e[:nq]) if g is not None and nq is not None else np.zeros(robot.nu)
    u_e = np.asarray(u_e, dtype=float)
    if u_e.shape != (robot.nu,):
        raise DimensionError(f"u_e has shape {u_e.shape}; the robot has nu={robot.nu}")
    _, A, B = robot.step_derivatives(x_e, u_e)
    return np.asarray(A), np.asarray(B), u_e
