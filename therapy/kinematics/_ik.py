"""Inverse kinematics: damped least squares for any chain, closed forms for the papers' legs."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from therapy.kinematics._chain import DHChain

Float = NDArray[np.float64]


class IKError(ValueError):
    """No joint configuration reaches the target (unreachable, or outside the joint limits)."""

    def __init__(self, message: str, residual: float = math.inf) -> None:
        super().__init__(message)
        self.residual = residual


@dataclass(frozen=True)
class IKResult:
    q: Float
    residual: float  # norm of the task-space error (m, rad) at q
    iterations: int
    restarts_used: int


def rotation_error(r_target: Float, r: Float) -> Float:
    """Rotation vector (rad, world frame) that takes ``r`` onto ``r_target``."""
    e = r_target @ r.T
    cos = max(-1.0, min(1.0, (np.trace(e) - 1.0) / 2.0))
    angle = math.acos(cos)
    v = np.array([e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1]])
    if angle < 1e-9:
        return 0.5 * v
    if math.pi - angle < 1e-6:
        # Near π the antisymmetric part vanishes: take the axis from the symmetric part.
        b = (e + np.eye(3)) / 2.0
        k = int(np.argmax(np.diag(b)))
        axis = b[:, k] / math.sqrt(max(b[k, k], 1e-300))
        return angle * axis
    return angle / (2.0 * math.sin(angle)) * v


def ik_dls(
    chain: DHChain,
    target: ArrayLike,
    q0: ArrayLike | None = None,
    *,
    position_only: bool | None = None,
    tol: float = 1e-9,
    max_iter: int = 300,
    restarts: int = 20,
    seed: int = 0,
    damping: float = 1e-2,
) -> IKResult:
    """Damped-least-squares IK that keeps every joint inside its ``qlim``.

    ``target`` is a 4×4 pose (full pose unless ``position_only=True``) or a 3-vector
    (position only). Starts at ``q0`` (default: mid-range / zeros), then up to ``restarts``
    random starts inside the limits. Steps are projected onto the limits, so the answer
    always respects them; when no start converges below ``tol`` an ``IKError`` says how far
    the best attempt stayed from the target.
    """
    tgt = np.asarray(target, dtype=float)
    if tgt.shape == (3,):
        if position_only is False:
            raise ValueError("target: a 3-vector is a position; give a 4×4 pose for full pose IK")
        position_only = True
        p_t, r_t = tgt, np.eye(3)
    elif tgt.shape == (4, 4):
        position_only = bool(position_only)
        p_t, r_t = tgt[:3, 3], tgt[:3, :3]
    else:
        raise ValueError(f"target must be a 3-vector or a 4×4 pose, got shape {tgt.shape}")
    if not np.all(np.isfinite(tgt)):
        raise ValueError("target must be finite")
    if tol <= 0 or max_iter < 1 or restarts < 0:
        raise ValueError("tol must be > 0, max_iter >= 1, restarts >= 0")

    lim = chain.qlim
    lo, hi = lim[:, 0], lim[:, 1]
    finite = np.isfinite(lo) & np.isfinite(hi)
    span_lo = np.where(np.isfinite(lo), lo, -math.pi)
    span_hi = np.where(np.isfinite(hi), hi, math.pi)
    rng = np.random.default_rng(seed)
    if q0 is None:
        start = np.clip(np.zeros(chain.n), lo, hi)
        start[finite] = 0.5 * (lo[finite] + hi[finite])
    else:
        start = np.clip(chain._check_q(q0, "q0"), lo, hi)
        if start.ndim != 1:
            raise ValueError(f"q0 must have shape ({chain.n},)")
    rows = slice(0, 3) if position_only else slice(0, 6)

    def error(qv: Float) -> Float:
        t = chain.fk(qv)
        e = np.zeros(6)
        e[:3] = p_t - t[:3, 3]
        if not position_only:
            e[3:] = rotation_error(r_t, t[:3, :3])
        return e[rows]

    def dls_step(jac: Float, err: Float, q: Float, lam: float) -> Float:
        # Projected damped least squares: a joint at a limit whose step would push it
        # further out is frozen and the step re-solved without it (an active set).
        free = np.ones(chain.n, dtype=bool)
        for _ in range(chain.n):
            jf = jac[:, free]
            step = np.zeros(chain.n)
            # damped pseudo-inverse by SVD: safe where J loses rank (straight knee)
            u, sv, vt = np.linalg.svd(jf, full_matrices=False)
            step[free] = vt.T @ ((sv / (sv * sv + lam * lam)) * (u.T @ err))
            blocked = free & (((q <= lo) & (step < 0)) | ((q >= hi) & (step > 0)))
            if not blocked.any():
                return step
            free &= ~blocked
            if not free.any():
                break
        return np.zeros(chain.n)

    best: tuple[float, Float, int] = (math.inf, start, 0)
    for attempt in range(restarts + 1):
        q = start.copy() if attempt == 0 else rng.uniform(span_lo, span_hi)
        lam = damping
        err = error(q)
        err_norm = float(np.linalg.norm(err))
        for it in range(1, max_iter + 1):
            if err_norm < tol:
                return IKResult(q, err_norm, it, attempt)
            jac = chain.jacobian(q)[rows]
            # Levenberg–Marquardt damping: shrink it when a step helps, grow it otherwise.
            while True:
                q_new = np.clip(q + dls_step(jac, err, q, lam), lo, hi)
                err_new = error(q_new)
                new_norm = float(np.linalg.norm(err_new))
                if new_norm < err_norm or lam > 1e3:
                    break
                lam *= 4.0
            if new_norm >= err_norm:
                break  # stuck (limits or singular): try another start
            q, err, err_norm = q_new, err_new, new_norm
            lam = max(lam / 8.0, 1e-9)
        if err_norm < tol:
            return IKResult(q, err_norm, max_iter, attempt)
        if err_norm < best[0]:
            best = (err_norm, q, attempt)
    raise IKError(
        f"target unreachable within joint limits: best residual {best[0]:.3g} "
        f"after {restarts + 1} starts (tol {tol:g})",
        residual=best[0],
    )


# -- closed forms of the papers -------------------------------------------------------------
def planar_2link_fk(q1_rad: float, q2_rad: float, l1_m: float, l2_m: float) -> tuple[float, float]:
    """Papers 003/004: x = l1 cos q1 + l2 cos(q1+q2), y = l1 sin q1 + l2 sin(q1+q2)."""
    return (
        l1_m * math.cos(q1_rad) + l2_m * math.cos(q1_rad + q2_rad),
        l1_m * math.sin(q1_rad) + l2_m * math.sin(q1_rad + q2_rad),
    )


def planar_2link_ik(
    x_m: float, y_m: float, l1_m: float, l2_m: float
) -> tuple[tuple[float, float], tuple[float, float]]:
    """Both solutions (q1, q2) of the planar 2-link leg (law of cosines, papers 003/004).

    Returns ``(positive_q2, negative_q2)``: the branch with q2 >= 0 first, then its mirror
    with q2 <= 0 (at the workspace boundary both are the same). Raises ``IKError`` when the
    point is farther than l1 + l2 or nearer than |l1 − l2|.
    """
    if l1_m <= 0 or l2_m <= 0:
        raise ValueError("l1_m and l2_m must be > 0")
    r2 = x_m * x_m + y_m * y_m
    c2 = (r2 - l1_m * l1_m - l2_m * l2_m) / (2.0 * l1_m * l2_m)
    if c2 > 1.0 + 1e-12 or c2 < -1.0 - 1e-12:
        raise IKError(
            f"point ({x_m:g}, {y_m:g}) is at {math.sqrt(r2):g} m, outside the annulus "
            f"[{abs(l1_m - l2_m):g}, {l1_m + l2_m:g}] m reachable by the two links"
        )
    c2 = max(-1.0, min(1.0, c2))
    out = []
    for sign in (1.0, -1.0):
        q2 = sign * math.acos(c2)
        q1 = math.atan2(y_m, x_m) - math.atan2(l2_m * math.sin(q2), l1_m + l2_m * math.cos(q2))
        out.append((math.remainder(q1, math.tau), q2))
    return out[0], out[1]


def planar_3link_ik(
    x_m: float, y_m: float, phi_rad: float, l1_m: float, l2_m: float, l3_m: float
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Hip–knee–ankle in the sagittal plane with the foot pitch ``phi = q1+q2+q3`` given.

    (x, y) is the tip of the third link (e.g. the toe); the ankle is found by stepping back
    along the foot, then the 2-link solution gives hip and knee. Both knee branches.
    """
    if l3_m < 0:
        raise ValueError("l3_m must be >= 0")
    ax, ay = x_m - l3_m * math.cos(phi_rad), y_m - l3_m * math.sin(phi_rad)
    sols = planar_2link_ik(ax, ay, l1_m, l2_m)
    res = [(q1, q2, math.remainder(phi_rad - q1 - q2, math.tau)) for q1, q2 in sols]
    return res[0], res[1]


def leg4dof_ik(
    x_m: float,
    y_m: float,
    z_m: float,
    phi_rad: float,
    l1_m: float,
    l2_m: float,
    l3_m: float,
) -> tuple[tuple[float, float, float, float], tuple[float, float, float, float]]:
    """Paper 001's leg (Table I): hip rotation, then hip/knee/ankle flexion in a vertical plane.

    (x, y, z) is the foot tip in the hip frame (z0 vertical) and ``phi = θ2+θ3+θ4`` the
    foot's angle below the horizontal in the leg plane, as in (4): p_x = c1·r, p_y = s1·r,
    p_z = −(l1 s2 + l2 s23 + l3 s234). Hip rotation θ1 = atan2(y, x) (the branch with the
    foot in front of the rotation axis); both knee branches are returned.
    """
    theta1 = math.atan2(y_m, x_m) if math.hypot(x_m, y_m) > 1e-12 else 0.0
    reach = math.hypot(x_m, y_m)
    sols = planar_3link_ik(reach, -z_m, phi_rad, l1_m, l2_m, l3_m)
    return (theta1, *sols[0]), (theta1, *sols[1])
