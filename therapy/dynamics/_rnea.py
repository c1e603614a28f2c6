"""Recursive Newton–Euler and the algorithms built on it, vectorised over samples.

Every function takes the static model (a ``DHChain``) first, Pinocchio style. Inside, each
sample is a column: vectors are (3, T) arrays, so one pass of numpy operations handles a whole
(T, n) trajectory. Quantities live in the chain's *joint frames* (z along the joint axis,
origin on it, see ``therapy.kinematics._chain``), where a revolute joint is a plain Rz(q).

The code is analytic in q (no abs, no branches on values), so a complex q flows through it:
``coriolis_matrix`` uses that for complex-step derivatives of M, exact to rounding.
"""

from __future__ import annotations

import cmath
import math
import weakref
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:  # the algorithms take the model; kinematics' chain calls them
    from therapy.kinematics import DHChain

Float = NDArray[np.float64]
Arr = NDArray[Any]

_COMPLEX_STEP = 1e-30  # complex-step size: no subtractive cancellation, so it can be tiny


def _cross_const(c: Float, v: Arr) -> Arr:
    """c × v for a constant 3-vector c and a (3, T) array v."""
    out = np.empty_like(v)
    np.multiply(v[2], c[1], out=out[0])
    out[0] -= c[2] * v[1]
    np.multiply(v[0], c[2], out=out[1])
    out[1] -= c[0] * v[2]
    np.multiply(v[1], c[0], out=out[2])
    out[2] -= c[1] * v[0]
    return out


def _cross(u: Arr, v: Arr) -> Arr:
    out = np.empty(np.broadcast_shapes(u.shape, v.shape), dtype=np.result_type(u, v))
    np.multiply(u[1], v[2], out=out[0])
    out[0] -= u[2] * v[1]
    np.multiply(u[2], v[0], out=out[1])
    out[1] -= u[0] * v[2]
    np.multiply(u[0], v[1], out=out[2])
    out[2] -= u[1] * v[0]
    return out


def _rotz_t(c: Arr, s: Arr, v: Arr) -> Arr:
    """Rz(q)ᵀ v (v: (3, ...) with c, s broadcasting against v[0])."""
    out = np.empty(np.broadcast_shapes(v.shape, (1, *np.shape(c))), dtype=np.result_type(v, c))
    np.multiply(c, v[0], out=out[0])
    out[0] += s * v[1]
    np.multiply(c, v[1], out=out[1])
    out[1] -= s * v[0]
    out[2] = v[2]
    return out


def _rotz(c: Arr, s: Arr, v: Arr) -> Arr:
    """Rz(q) v."""
    out = np.empty(np.broadcast_shapes(v.shape, (1, *np.shape(c))), dtype=np.result_type(v, c))
    np.multiply(c, v[0], out=out[0])
    out[0] -= s * v[1]
    np.multiply(c, v[1], out=out[1])
    out[1] += s * v[0]
    out[2] = v[2]
    return out


def _as_columns(chain: DHChain, **arrays: ArrayLike) -> tuple[bool, int, list[Arr]]:
    """Check shapes, broadcast to a common T and return (batch, T, [(n, T) arrays])."""
    checked = {k: chain._check_q(v, k) for k, v in arrays.items()}
    batch = any(a.ndim == 2 for a in checked.values())
    t = max((a.shape[0] for a in checked.values() if a.ndim == 2), default=1)
    cols = []
    for k, a in checked.items():
        if a.ndim == 2 and a.shape[0] != t:
            raise ValueError(f"{k} has {a.shape[0]} samples, expected {t}")
        a2 = a if a.ndim == 2 else np.broadcast_to(a, (t, chain.n))
        cols.append(np.ascontiguousarray(a2.T))
    return batch, t, cols


def _rnea_columns(chain: DHChain, q: Arr, qd: Arr, qdd: Arr, gravity: Float) -> Arr:
    """RNEA on column data: q, qd, qdd of shape (n, T) → torques (n, T)."""
    f = chain.frames
    n, t = q.shape
    dtype = np.result_type(q, qd, qdd, float)
    w: Arr = np.zeros((3, t), dtype=dtype)
    dw: Arr = np.zeros((3, t), dtype=dtype)
    acc: Arr = np.empty((3, t), dtype=dtype)
    acc[:] = -gravity[:, None]  # base accelerating upwards ≡ gravity on every link
    moving = False  # w and dw are still exactly zero (skips work on the first link)
    cs: list[tuple[Arr, Arr]] = []
    ps: list[Arr | None] = []  # None: the constant tree offset (revolute joints)
    forces: list[Arr | None] = []
    moments: list[Arr | None] = []
    for i in range(n):
        cr = f.tree[i, :3, :3]
        crt = np.ascontiguousarray(cr.T)
        p0 = f.tree[i, :3, 3]
        if f.prismatic[i]:
            p = f.tree[i, :3, 3:4] + cr[:, 2:3] * q[i]
            ps.append(p)
        else:
            p = np.broadcast_to(f.tree[i, :3, 3:4], (3, t))
            ps.append(None)
        # acceleration of the new origin, still in the parent's axes
        if moving:
            ww = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
            if f.prismatic[i]:
                wp = w[0] * p[0] + w[1] * p[1] + w[2] * p[2]
                a_par = acc + _cross(dw, p) + w * wp - p * ww
            else:
                wp = p0[0] * w[0] + p0[1] * w[1] + p0[2] * w[2]
                a_par = acc - _cross_const(p0, dw) + w * wp - p0[:, None] * ww
            u_w, u_dw, u_a = crt @ w, crt @ dw, crt @ a_par
        else:
            u_w, u_dw, u_a = w, dw, crt @ acc
        if f.prismatic[i]:
            cs.append((np.ones(t), np.zeros(t)))
            w, dw, acc = u_w.copy(), u_dw.copy(), u_a
            acc[0] += 2.0 * qd[i] * w[1]
            acc[1] -= 2.0 * qd[i] * w[0]
            acc[2] += qdd[i]
        else:
            c, s = np.cos(q[i]), np.sin(q[i])
            cs.append((c, s))
            acc = _rotz_t(c, s, u_a)
            if moving:
                w = _rotz_t(c, s, u_w)
                dw = _rotz_t(c, s, u_dw)
                dw[0] += qd[i] * w[1]
                dw[1] -= qd[i] * w[0]
                dw[2] += qdd[i]
                w[2] += qd[i]
            else:
                w, dw = np.zeros((3, t), dtype=dtype), np.zeros((3, t), dtype=dtype)
                w[2] = qd[i]
                dw[2] = qdd[i]
                moving = True
        if f.mass[i] == 0.0 and not f.inertia_j[i].any():
            forces.append(None)  # a massless link only passes its child's load on
            moments.append(None)
            continue
        com = f.com_j[i]
        # a_c = a + dw × c + w × (w × c), with dw × c = −(c × dw), w × (w × c) = w(w·c) − c|w|²
        wc = com[0] * w[0] + com[1] * w[1] + com[2] * w[2]
        ww = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
        ac = acc - _cross_const(com, dw) + w * wc - com[:, None] * ww
        inertia = f.inertia_j[i]
        iw = inertia @ w
        forces.append(f.mass[i] * ac)
        moments.append(inertia @ dw + _cross(w, iw))
    tau = np.zeros((n, t), dtype=dtype)
    fc: Arr | None = None
    nc: Arr | None = None
    for i in range(n - 1, -1, -1):
        fi, ni = forces[i], moments[i]
        if fi is not None and ni is not None:
            ni = ni + _cross_const(f.com_j[i], fi)
        if fc is not None and nc is not None:
            # child's force and moment into this joint frame: R_{i+1} = C_{i+1} Rz(q_{i+1})
            cr = f.tree[i + 1, :3, :3]
            c, s = cs[i + 1]
            fr = cr @ _rotz(c, s, fc)
            nr = cr @ _rotz(c, s, nc)
            pc = ps[i + 1]
            nr += _cross(pc, fr) if pc is not None else _cross_const(f.tree[i + 1, :3, 3], fr)
            fi = fr if fi is None else fi + fr
            ni = nr if ni is None else ni + nr
        if fi is None or ni is None:
            continue  # nothing with mass from here to the tip: zero torque
        tau[i] = fi[2] if f.prismatic[i] else ni[2]
        fc, nc = fi, ni
    return tau


def rnea(
    chain: DHChain,
    q: ArrayLike,
    qd: ArrayLike,
    qdd: ArrayLike,
    *,
    gravity: ArrayLike | None = None,
) -> Float:
    """Inverse dynamics τ = M(q) q̈ + C(q, q̇) q̇ + g(q) by recursive Newton–Euler.

    q, qd, qdd: (n,) or (T, n) (rad, rad/s, rad/s²; m, m/s, m/s² for prismatic joints);
    returns τ (N·m / N) of the same leading shape. ``gravity`` overrides the chain's.
    """
    g = chain.gravity if gravity is None else np.asarray(gravity, dtype=float)
    if g.shape != (3,) or not np.all(np.isfinite(g)):
        raise ValueError("gravity must be 3 finite numbers (m/s², world frame)")
    if np.ndim(q) == 1 and np.ndim(qd) == 1 and np.ndim(qdd) == 1:
        # one sample (a control tick): plain floats beat numpy's per-call overhead ~15×
        qa, qda, qdda = (chain._check_q(v, k) for k, v in (("q", q), ("qd", qd), ("qdd", qdd)))
        if not (np.iscomplexobj(qa) or np.iscomplexobj(qda) or np.iscomplexobj(qdda)):
            return np.array(
                _rnea_one(_scalar_consts(chain), qa.tolist(), qda.tolist(), qdda.tolist(), g)
            )
    batch, _, (qc, qdc, qddc) = _as_columns(chain, q=q, qd=qd, qdd=qdd)
    tau = _rnea_columns(chain, qc, qdc, qddc, g)
    out = tau.T
    return out if batch else out[0]


_ZERO_G = np.zeros(3)

_LinkConsts = tuple[Any, ...]
_CONSTS: weakref.WeakKeyDictionary[DHChain, list[_LinkConsts]] = weakref.WeakKeyDictionary()


def _scalar_consts(chain: DHChain) -> list[_LinkConsts]:
    """Per-link constants as Python floats for the one-sample RNEA (cached per chain)."""
    consts = _CONSTS.get(chain)
    if consts is None:
        f = chain.frames
        consts = []
        for i in range(chain.n):
            inertia = f.inertia_j[i]
            consts.append(
                (
                    bool(f.prismatic[i]),
                    tuple(f.tree[i, :3, :3].ravel().tolist()),
                    tuple(f.tree[i, :3, 3].tolist()),
                    float(f.mass[i]),
                    tuple(f.com_j[i].tolist()),
                    tuple(inertia[[0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]].tolist()),
                )
            )
        _CONSTS[chain] = consts
    return consts


def _rnea_one(
    consts: list[_LinkConsts],
    q: list[Any],
    qd: list[float],
    qdd: list[float],
    g: Float,
    trig: tuple[Callable[[Any], Any], Callable[[Any], Any]] = (math.cos, math.sin),
) -> list[Any]:
    """The same recursion as ``_rnea_columns`` for one sample, in plain floats.

    ``trig=(cmath.cos, cmath.sin)`` lets complex q through (complex-step derivatives).
    """
    cos, sin = trig
    wx = wy = wz = 0.0
    bx = by = bz = 0.0  # angular acceleration
    ax, ay, az = (-float(g[0]), -float(g[1]), -float(g[2]))
    saved = []
    for i, (pris, r, p0, mass, com, ine) in enumerate(consts):
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = r
        px, py, pz = p0
        qi = q[i]
        if pris:
            px, py, pz = px + r02 * qi, py + r12 * qi, pz + r22 * qi
        wp = wx * px + wy * py + wz * pz
        ww = wx * wx + wy * wy + wz * wz
        apx = ax + by * pz - bz * py + wx * wp - px * ww
        apy = ay + bz * px - bx * pz + wy * wp - py * ww
        apz = az + bx * py - by * px + wz * wp - pz * ww
        # Cᵀ · v
        uwx = r00 * wx + r10 * wy + r20 * wz
        uwy = r01 * wx + r11 * wy + r21 * wz
        uwz = r02 * wx + r12 * wy + r22 * wz
        ubx = r00 * bx + r10 * by + r20 * bz
        uby = r01 * bx + r11 * by + r21 * bz
        ubz = r02 * bx + r12 * by + r22 * bz
        uax = r00 * apx + r10 * apy + r20 * apz
        uay = r01 * apx + r11 * apy + r21 * apz
        uaz = r02 * apx + r12 * apy + r22 * apz
        qdi, qddi = qd[i], qdd[i]
        if pris:
            c, s = 1.0, 0.0
            wx, wy, wz = uwx, uwy, uwz
            bx, by, bz = ubx, uby, ubz
            ax = uax + 2.0 * qdi * wy
            ay = uay - 2.0 * qdi * wx
            az = uaz + qddi
        else:
            c, s = cos(qi), sin(qi)
            wx, wy, wz = c * uwx + s * uwy, c * uwy - s * uwx, uwz
            bx = c * ubx + s * uby + qdi * wy
            by = c * uby - s * ubx - qdi * wx
            bz = ubz + qddi
            ax, ay, az = c * uax + s * uay, c * uay - s * uax, uaz
            wz += qdi
        cx, cy, cz = com
        wc = wx * cx + wy * cy + wz * cz
        ww = wx * wx + wy * wy + wz * wz
        acx = ax + by * cz - bz * cy + wx * wc - cx * ww
        acy = ay + bz * cx - bx * cz + wy * wc - cy * ww
        acz = az + bx * cy - by * cx + wz * wc - cz * ww
        ixx, iyy, izz, ixy, ixz, iyz = ine
        iwx = ixx * wx + ixy * wy + ixz * wz
        iwy = ixy * wx + iyy * wy + iyz * wz
        iwz = ixz * wx + iyz * wy + izz * wz
        fx, fy, fz = mass * acx, mass * acy, mass * acz
        nx = ixx * bx + ixy * by + ixz * bz + wy * iwz - wz * iwy + cy * fz - cz * fy
        ny = ixy * bx + iyy * by + iyz * bz + wz * iwx - wx * iwz + cz * fx - cx * fz
        nz = ixz * bx + iyz * by + izz * bz + wx * iwy - wy * iwx + cx * fy - cy * fx
        saved.append((c, s, px, py, pz, fx, fy, fz, nx, ny, nz))
    n = len(consts)
    tau = [0.0] * n
    cfx = cfy = cfz = cnx = cny = cnz = 0.0
    for i in range(n - 1, -1, -1):
        _, _, _, _, _, fx, fy, fz, nx, ny, nz = saved[i]
        if i < n - 1:
            r00, r01, r02, r10, r11, r12, r20, r21, r22 = consts[i + 1][1]
            c, s, px, py, pz = saved[i + 1][:5]
            # R_{i+1} v = C · Rz(q) v
            vx, vy = c * cfx - s * cfy, s * cfx + c * cfy
            frx = r00 * vx + r01 * vy + r02 * cfz
            fry = r10 * vx + r11 * vy + r12 * cfz
            frz = r20 * vx + r21 * vy + r22 * cfz
            vx, vy = c * cnx - s * cny, s * cnx + c * cny
            nrx = r00 * vx + r01 * vy + r02 * cnz
            nry = r10 * vx + r11 * vy + r12 * cnz
            nrz = r20 * vx + r21 * vy + r22 * cnz
            fx, fy, fz = fx + frx, fy + fry, fz + frz
            nx += nrx + py * frz - pz * fry
            ny += nry + pz * frx - px * frz
            nz += nrz + px * fry - py * frx
        tau[i] = fz if consts[i][0] else nz
        cfx, cfy, cfz, cnx, cny, cnz = fx, fy, fz, nx, ny, nz
    return tau


def _mass_matrix_columns(chain: DHChain, q: Arr) -> Arr:
    """M for q of shape (n, T): returns (T, n, n), one RNEA column per unit acceleration."""
    n, t = q.shape
    qb = np.repeat(q, n, axis=1)  # sample-major: columns t*n + j
    eye = np.tile(np.eye(n), (1, t))
    tau = _rnea_columns(chain, qb, np.zeros((n, n * t)), eye, _ZERO_G)
    return tau.reshape(n, t, n).transpose(1, 0, 2)  # [t, row, col]


def _crba_one(
    chain: DHChain,
    q: list[Any],
    trig: tuple[Callable[[Any], Any], Callable[[Any], Any]] = (math.cos, math.sin),
) -> list[list[Any]]:
    """Composite-rigid-body algorithm for one sample, in plain floats.

    Each composite body is (mass, first moment h = m·c, rotational inertia J about the joint
    origin) in its joint frame; a unit acceleration of joint i makes the composite i push
    with (f, n) = (z × h, J z) (revolute) or (m z, h × z) (prismatic), carried to the root.
    """
    cos, sin = trig
    consts = _scalar_consts(chain)
    n = len(consts)
    rot: list[tuple[Any, ...]] = []
    pos: list[tuple[Any, Any, Any]] = []
    comp: list[list[Any]] = []  # m, hx, hy, hz, Jxx, Jyy, Jzz, Jxy, Jxz, Jyz
    for i, (pris, r, p0, mass, com, ine) in enumerate(consts):
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = r
        qi = q[i]
        if pris:
            rot.append(r)
            pos.append((p0[0] + r02 * qi, p0[1] + r12 * qi, p0[2] + r22 * qi))
        else:
            c, s = cos(qi), sin(qi)
            # C · Rz(q)
            rot.append(
                (
                    r00 * c + r01 * s, r01 * c - r00 * s, r02,
                    r10 * c + r11 * s, r11 * c - r10 * s, r12,
                    r20 * c + r21 * s, r21 * c - r20 * s, r22,
                )
            )  # fmt: skip
            pos.append(p0)
        cx, cy, cz = com
        cc = cx * cx + cy * cy + cz * cz
        ixx, iyy, izz, ixy, ixz, iyz = ine
        comp.append(
            [
                mass, mass * cx, mass * cy, mass * cz,
                ixx + mass * (cc - cx * cx), iyy + mass * (cc - cy * cy),
                izz + mass * (cc - cz * cz), ixy - mass * cx * cy,
                ixz - mass * cx * cz, iyz - mass * cy * cz,
            ]
        )  # fmt: skip
    for i in range(n - 1, 0, -1):
        m, hx, hy, hz, jxx, jyy, jzz, jxy, jxz, jyz = comp[i]
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot[i]
        px, py, pz = pos[i]
        # J' = R J Rᵀ + (2 p·h' + m|p|²) I − (p h'ᵀ + h' pᵀ + m p pᵀ), h' = R h
        a = (
            (r00 * jxx + r01 * jxy + r02 * jxz, r00 * jxy + r01 * jyy + r02 * jyz,
             r00 * jxz + r01 * jyz + r02 * jzz),
            (r10 * jxx + r11 * jxy + r12 * jxz, r10 * jxy + r11 * jyy + r12 * jyz,
             r10 * jxz + r11 * jyz + r12 * jzz),
            (r20 * jxx + r21 * jxy + r22 * jxz, r20 * jxy + r21 * jyy + r22 * jyz,
             r20 * jxz + r21 * jyz + r22 * jzz),
        )  # fmt: skip
        rr = ((r00, r01, r02), (r10, r11, r12), (r20, r21, r22))
        jr = [[sum(a[u][k] * rr[v][k] for k in range(3)) for v in range(3)] for u in range(3)]
        gx = r00 * hx + r01 * hy + r02 * hz
        gy = r10 * hx + r11 * hy + r12 * hz
        gz = r20 * hx + r21 * hy + r22 * hz
        ph = px * gx + py * gy + pz * gz
        pp = px * px + py * py + pz * pz
        diag = 2.0 * ph + m * pp
        pv, gv = (px, py, pz), (gx, gy, gz)

        def sym(u: int, v: int) -> float:
            return pv[u] * gv[v] + gv[u] * pv[v] + m * pv[u] * pv[v]  # noqa: B023

        par = comp[i - 1]
        par[0] += m
        par[1] += gx + m * px
        par[2] += gy + m * py
        par[3] += gz + m * pz
        par[4] += jr[0][0] + diag - sym(0, 0)
        par[5] += jr[1][1] + diag - sym(1, 1)
        par[6] += jr[2][2] + diag - sym(2, 2)
        par[7] += jr[0][1] - sym(0, 1)
        par[8] += jr[0][2] - sym(0, 2)
        par[9] += jr[1][2] - sym(1, 2)
    out: list[list[Any]] = [[0.0] * n for _ in range(n)]
    for i in range(n):
        m, hx, hy, hz, jxx, jyy, jzz, jxy, jxz, jyz = comp[i]
        if consts[i][0]:
            fx, fy, fz = 0.0, 0.0, m
            nx, ny, nz = hy, -hx, 0.0
        else:
            fx, fy, fz = -hy, hx, 0.0
            nx, ny, nz = jxz, jyz, jzz
        out[i][i] = fz if consts[i][0] else nz
        for j in range(i - 1, -1, -1):
            r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot[j + 1]
            px, py, pz = pos[j + 1]
            fx, fy, fz = (
                r00 * fx + r01 * fy + r02 * fz,
                r10 * fx + r11 * fy + r12 * fz,
                r20 * fx + r21 * fy + r22 * fz,
            )
            nx, ny, nz = (
                r00 * nx + r01 * ny + r02 * nz + py * fz - pz * fy,
                r10 * nx + r11 * ny + r12 * nz + pz * fx - px * fz,
                r20 * nx + r21 * ny + r22 * nz + px * fy - py * fx,
            )
            out[j][i] = out[i][j] = fz if consts[j][0] else nz
    return out


def mass_matrix(chain: DHChain, q: ArrayLike) -> Float:
    """Joint-space inertia M(q), (n, n) or (T, n, n).

    One sample: the composite-rigid-body algorithm in floats. Trajectories: column j is
    RNEA(q, 0, e_j) without gravity, vectorised (the tests check the two agree).
    """
    if np.ndim(q) == 1:
        qa = chain._check_q(q)
        if not np.iscomplexobj(qa):
            return np.array(_crba_one(chain, qa.tolist()))
    batch, _, (qc,) = _as_columns(chain, q=q)
    m = _mass_matrix_columns(chain, qc)
    return m if batch else m[0]


def gravity_torque(chain: DHChain, q: ArrayLike) -> Float:
    """Torque that holds the chain still against gravity: RNEA(q, 0, 0)."""
    qa = chain._check_q(q)
    z = np.zeros(qa.shape)
    return rnea(chain, qa, z, z)


def bias_torque(chain: DHChain, q: ArrayLike, qd: ArrayLike) -> Float:
    """C(q, q̇) q̇ + g(q) = RNEA(q, q̇, 0)."""
    qa = chain._check_q(q)
    return rnea(chain, qa, qd, np.zeros(np.broadcast_shapes(qa.shape, np.shape(qd))))


def coriolis_matrix(chain: DHChain, q: ArrayLike, qd: ArrayLike) -> Float:
    """Coriolis/centrifugal matrix from the Christoffel symbols of M.

    C = ½ (Ṁ + D − Dᵀ) with D = ∂(M q̇)/∂q; this is exactly C_kj = Σ_i Γ_ijk q̇_i, so C q̇ is
    the velocity torque and Ṁ − 2C = Dᵀ − D is skew-symmetric. Ṁ and D come from
    complex-step derivatives of RNEA (exact to rounding, no step-size tuning).
    (n, n), or (T, n, n) for (T, n) inputs.
    """
    batch, t, (qc, qdc) = _as_columns(chain, q=q, qd=qd)
    n = chain.n
    h = _COMPLEX_STEP
    if not batch and not np.iscomplexobj(qc):
        # one sample: the float algorithms, run on complex numbers
        trig = (cmath.cos, cmath.sin)
        qs, qds = qc[:, 0].tolist(), qdc[:, 0].tolist()
        consts = _scalar_consts(chain)
        d1 = np.empty((n, n))
        for j in range(n):
            qj: list[Any] = list(qs)
            qj[j] = complex(qs[j], h)
            d1[:, j] = np.array(_rnea_one(consts, qj, [0.0] * n, qds, _ZERO_G, trig)).imag / h
        qm = [complex(a, h * b) for a, b in zip(qs, qds, strict=True)]
        mdot1 = np.array(_crba_one(chain, qm, trig)).imag / h
        return np.asarray(0.5 * (mdot1 + d1 - d1.T))
    # D[:, j] = ∂/∂q_j (M q̇) = Im RNEA(q + i h e_j, 0, q̇; g = 0) / h
    qb = np.repeat(qc, n, axis=1).astype(complex)
    qb += 1j * h * np.tile(np.eye(n), (1, t))
    qdb = np.repeat(qdc, n, axis=1)
    d = _rnea_columns(chain, qb, np.zeros((n, n * t)), qdb, _ZERO_G).imag / h
    d = d.reshape(n, t, n).transpose(1, 0, 2)
    # Ṁ = dM/dq · q̇ = Im M(q + i h q̇) / h
    mdot = _mass_matrix_columns(chain, qc + 1j * h * qdc).imag / h
    c = 0.5 * (mdot + d - d.transpose(0, 2, 1))
    return c if batch else c[0]


def mass_matrix_derivative(chain: DHChain, q: ArrayLike, qd: ArrayLike) -> Float:
    """Ṁ(q, q̇) = Σ_i ∂M/∂q_i q̇_i (complex step), (n, n) or (T, n, n)."""
    batch, _, (qc, qdc) = _as_columns(chain, q=q, qd=qd)
    mdot = _mass_matrix_columns(chain, qc + 1j * _COMPLEX_STEP * qdc).imag / _COMPLEX_STEP
    return mdot if batch else mdot[0]


def forward_dynamics(chain: DHChain, q: ArrayLike, qd: ArrayLike, tau: ArrayLike) -> Float:
    """q̈ = M(q)⁻¹ (τ − C q̇ − g); (n,) or (T, n)."""
    batch, t, (qc, qdc, tc) = _as_columns(chain, q=q, qd=qd, tau=tau)
    if not batch:
        qs, qds = qc[:, 0].tolist(), qdc[:, 0].tolist()
        m = np.array(_crba_one(chain, qs))[None]
        b = np.array(_rnea_one(_scalar_consts(chain), qs, qds, [0.0] * chain.n, chain.gravity))
        rhs = (tc[:, 0] - b)[None, :, None]
    else:
        m = _mass_matrix_columns(chain, qc)
        b = _rnea_columns(chain, qc, qdc, np.zeros_like(qc), chain.gravity)
        rhs = (tc - b).T[:, :, None]
    try:
        qdd = np.linalg.solve(m, rhs)[:, :, 0]
    except np.linalg.LinAlgError as exc:
        raise ValueError(
            "mass matrix is singular: a joint moves no mass (give its link mass or inertia)"
        ) from exc
    return qdd if batch else qdd[0]


def _link_velocities(chain: DHChain, q: Arr, qd: Arr) -> tuple[list[Arr], list[Arr]]:
    """Angular velocity and origin velocity of every joint frame, in that frame: (3, T) each."""
    f = chain.frames
    n, t = q.shape
    w: Arr = np.zeros((3, t))
    v: Arr = np.zeros((3, t))
    ws, vs = [], []
    for i in range(n):
        cr = f.tree[i, :3, :3]
        crt = cr.T
        p = f.tree[i, :3, 3:4] + (cr[:, 2:3] * q[i] if f.prismatic[i] else 0.0)
        v_par = v + _cross(w, np.broadcast_to(p, (3, t)))
        if f.prismatic[i]:
            w, v = crt @ w, crt @ v_par
            v[2] += qd[i]
        else:
            c, s = np.cos(q[i]), np.sin(q[i])
            w, v = _rotz_t(c, s, crt @ w), _rotz_t(c, s, crt @ v_par)
            w[2] += qd[i]
        ws.append(w)
        vs.append(v)
    return ws, vs


def kinetic_energy(chain: DHChain, q: ArrayLike, qd: ArrayLike) -> Float:
    """Σ ½ m v_c² + ½ ωᵀ I ω (J) from link velocities (not from M: an independent route)."""
    batch, _, (qc, qdc) = _as_columns(chain, q=q, qd=qd)
    f = chain.frames
    ws, vs = _link_velocities(chain, qc, qdc)
    ke = np.zeros(qc.shape[1])
    for i, (w, v) in enumerate(zip(ws, vs, strict=True)):
        vc = v + _cross(w, np.broadcast_to(f.com_j[i][:, None], w.shape))
        ke += 0.5 * f.mass[i] * np.einsum("it,it->t", vc, vc)
        ke += 0.5 * np.einsum("it,it->t", w, f.inertia_j[i] @ w)
    return ke if batch else ke[0]


def potential_energy(chain: DHChain, q: ArrayLike) -> Float:
    """−Σ m_i g·p_c,i (J), zero at the world origin."""
    qa = chain._check_q(q)
    pc = chain.com_positions(qa)
    pe = -np.einsum("...ni,n,i->...", pc, chain.frames.mass, chain.gravity)
    return np.asarray(pe)


def tool_wrench_torque(chain: DHChain, q: ArrayLike, wrench: ArrayLike) -> Float:
    """Joint torques (N·m / N) produced by a wrench acting ON the tool: Jᵀ w.

    ``wrench`` = (fx, fy, fz, mx, my, mz) in world axes, the force applied at the tool-frame
    origin (e.g. the ground reaction on the sole, or a load). The torque the drives must add
    to follow a motion under that wrench is ``inverse_dynamics(...) − tool_wrench_torque(...)``.
    (n,) or (T, n) for q (T, n) and wrench (6,) or (T, 6).
    """
    qa = chain._check_q(q)
    w = np.asarray(wrench, dtype=float)
    if w.shape[-1:] != (6,) or w.ndim > 2 or not np.all(np.isfinite(w)):
        raise ValueError(f"wrench must have shape (6,) or (T, 6) and be finite, got {w.shape}")
    jac = chain.jacobian(qa)
    return np.asarray(np.einsum("...ki,...k->...i", jac, w))
