"""Between the maths and the wire: beliefs and policies to messages and back.

The receiving side checks every decoded message for sense before it lets it
near its estimator or controller; a message that fails is counted as rejected
under a reason and dropped.
"""

from __future__ import annotations

import numpy as np

from evtele.control.policies import AffinePolicy, Policy
from evtele.estimation.belief import Gaussian
from evtele.nodes.base import NodeCounters
from evtele.security.plausibility import Plausibility, estimate_problem, policy_problem
from evtele.wire import EstimateMsg, PolicyMsg

__all__ = [
    "estimate_msg",
    "belief_from_msg",
    "belief_from_msg_checked",
    "policy_msg",
    "affine_arrays",
    "policy_from_wire",
    "policy_from_msg",
]


def estimate_msg(b: Gaussian) -> EstimateMsg:
    return EstimateMsg(step=b.k, mean=np.asarray(b.mean), cov=np.asarray(b.cov))


def belief_from_msg(msg: EstimateMsg) -> Gaussian:
    return Gaussian(msg.mean, msg.cov, int(msg.step))


def belief_from_msg_checked(
    msg: object, n: int, k: int, counters: NodeCounters, limits: Plausibility | None = None
) -> Gaussian | None:
    """The belief in ``msg`` if it is an estimate the operator can use at step ``k``.

    An estimate of an earlier step is usable (protocol v2: the operator
    re-propagates it); one from a later step than ``k`` is not. With
    ``limits``, an estimate outside them is rejected as ``implausible``
    (:mod:`evtele.security.plausibility`).
    """
    if not isinstance(msg, EstimateMsg):
        counters.reject("unexpected_type")
        return None
    # an EstimateMsg holds read-only float64 arrays, mean [nx] and cov [nx, nx]
    mean, cov = msg.mean, msg.cov
    if mean.shape != (n,):
        counters.reject("wrong_dimension")
        return None
    if int(msg.step) > k:
        counters.reject("future_step")
        return None
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
        counters.reject("non_finite")
        return None
    try:
        np.linalg.cholesky(0.5 * (cov + cov.T))
    except np.linalg.LinAlgError:
        counters.reject("covariance_not_pd")
        return None
    if limits is not None and estimate_problem(mean, cov, limits) is not None:
        counters.reject("implausible")
        return None
    return Gaussian(mean, cov, int(msg.step))


def policy_msg(
    policy: Policy, origin: int | None = None, x_ref: np.ndarray | None = None
) -> PolicyMsg:
    """Any policy with per-step ``F [M, nu, nx]`` and ``r [M, nu]`` (eq. 10).

    With ``origin`` (the decision step of the policy it belongs to) the
    message is a segment (PROTOCOL.md, section 5). ``x_ref [>= M, nx]``: the
    nominal states the policy was designed around, which compact encodings
    use (:mod:`evtele.policy_codec`).
    """
    F, r = affine_arrays(policy)
    if x_ref is not None and (np.ndim(x_ref) != 2 or np.shape(x_ref)[0] < F.shape[0]):
        x_ref = None
    return PolicyMsg(k0=int(policy.k0), F=F, r=r, origin=origin, x_ref=x_ref)


def affine_arrays(policy: Policy) -> tuple[np.ndarray, np.ndarray]:
    """``(F [M, nu, nx], r [M, nu])`` of a policy in the form of eq. (10).

    A constant-gain policy (8) becomes one step, which the receiver holds
    beyond its horizon.
    """
    F = np.asarray(policy.F, dtype=np.float64)  # type: ignore[attr-defined]  # affine: has F
    if F.ndim == 2:
        F = F[None]
    r = getattr(policy, "r", None)
    r = np.zeros(F.shape[:2]) if r is None else np.asarray(r, dtype=float)
    if r.ndim == 1:
        r = r[None]
    return F, r


def policy_from_wire(msg: PolicyMsg, u_min: np.ndarray, u_max: np.ndarray) -> AffinePolicy:
    return AffinePolicy(
        k0=int(msg.k0),
        F=msg.F,  # float64 already (AffinePolicy keeps a copy)
        r=msg.r,
        u_min=u_min,
        u_max=u_max,
    )


def policy_from_msg(
    msg: object,
    nx: int,
    nu: int,
    u_min: np.ndarray,
    u_max: np.ndarray,
    k: int,
    counters: NodeCounters,
    limits: Plausibility | None = None,
) -> AffinePolicy | None:
    """The policy in ``msg`` if the robot can run it (received at step ``k``).

    A policy may start in the future: it takes effect at its first step
    ``k0`` (protocol v2); whether it arrived in time is the node's business.
    With ``limits``, a policy whose gains or offsets exceed them, that starts
    too far ahead or whose horizon has ended before ``k``, is rejected as
    ``implausible`` (:mod:`evtele.security.plausibility`).
    """
    if not isinstance(msg, PolicyMsg):
        counters.reject("unexpected_type")
        return None
    # a PolicyMsg holds read-only float64 arrays, F [M, nu', nx'] and r [M, nu'], M >= 1
    F, r = msg.F, msg.r
    if F.shape[1:] != (nu, nx):
        counters.reject("wrong_dimension")
        return None
    if not (np.all(np.isfinite(F)) and np.all(np.isfinite(r))):
        counters.reject("non_finite")
        return None
    if limits is not None and policy_problem(F, r, int(msg.k0), k, limits) is not None:
        counters.reject("implausible")
        return None
    return policy_from_wire(msg, u_min, u_max)
