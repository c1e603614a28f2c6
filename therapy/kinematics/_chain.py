"""D-H links and chains: the static model every kinematic and dynamic algorithm reads.

A chain is a list of D-H links (robotics-toolbox-python style). Internally each link is
factored as ``A · J(q) · B`` where ``J`` is a rotation about or translation along the local
z axis and ``A``/``B`` are constant; the frame after ``A · J`` is the *joint frame* (origin on
the joint axis, z along it). Every algorithm (fk, jacobian, RNEA) runs on those joint frames,
so standard and modified D-H, revolute and prismatic share one code path.

- standard:  ``T_i = Rz(theta) Tz(d) Tx(a) Rx(alpha)`` — joint i moves about z_{i-1};
- modified:  ``T_i = Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_i) Tz(d_i)`` — joint i moves about z_i
  (``a``/``alpha`` of a modified link are Craig's a_{i-1}/alpha_{i-1}).

Revolute: ``theta = q + offset`` with ``d`` fixed. Prismatic: ``d + offset + q`` with the
fixed angle ``theta``. A link's ``com`` is in its own D-H frame i and ``inertia`` is about the
centre of mass in that frame, for both conventions (the robotics-toolbox convention).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from therapy.kinematics._ik import IKResult

Float = NDArray[np.float64]
JointKind = Literal["revolute", "prismatic"]
Convention = Literal["standard", "modified"]

_KINDS = ("revolute", "prismatic")
_CONVENTIONS = ("standard", "modified")


def rot_x(angle_rad: float) -> Float:
    """4×4 homogeneous rotation about x."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]], dtype=float)


def rot_z(angle_rad: float) -> Float:
    """4×4 homogeneous rotation about z."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)


def trans(x_m: float = 0.0, y_m: float = 0.0, z_m: float = 0.0) -> Float:
    """4×4 homogeneous translation."""
    t = np.eye(4)
    t[:3, 3] = (x_m, y_m, z_m)
    return t


def _finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def _as_transform(name: str, value: ArrayLike | None) -> Float:
    if value is None:
        return np.eye(4)
    t = np.array(value, dtype=float)
    if t.shape != (4, 4) or not np.all(np.isfinite(t)):
        raise ValueError(f"{name} must be a finite 4×4 homogeneous transform")
    r = t[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-9) or np.linalg.det(r) < 0:
        raise ValueError(f"{name} rotation part must be a proper rotation matrix")
    if not np.allclose(t[3], (0, 0, 0, 1)):
        raise ValueError(f"{name} last row must be (0, 0, 0, 1)")
    return t


@dataclass(frozen=True, eq=False)
class DHLink:
    """One D-H link: geometry, joint kind, mass properties and joint limits.

    Lengths in metres, angles in radians, ``mass`` in kg, ``com`` (m) in link frame i,
    ``inertia`` (kg·m²) about the centre of mass, axes of link frame i. ``qlim`` is
    ``(lo, hi)`` in rad (revolute) or m (prismatic); ``theta`` is the fixed joint angle of a
    prismatic link (ignored for revolute links, whose angle is ``q + offset``).
    """

    a: float
    alpha: float
    d: float
    offset: float = 0.0
    kind: JointKind = "revolute"
    mass: float = 0.0
    com: tuple[float, float, float] | Sequence[float] | Float = (0.0, 0.0, 0.0)
    inertia: Any = field(default_factory=lambda: np.zeros((3, 3)), repr=False)
    qlim: tuple[float, float] | None = None
    theta: float = 0.0
    name: str = ""

    def __post_init__(self) -> None:
        for f in ("a", "alpha", "d", "offset", "theta"):
            object.__setattr__(self, f, _finite(f, getattr(self, f)))
        if self.kind not in _KINDS:
            raise ValueError(f"kind must be 'revolute' or 'prismatic', got {self.kind!r}")
        mass = _finite("mass", self.mass)
        if mass < 0:
            raise ValueError(f"mass must be >= 0 kg, got {mass}")
        object.__setattr__(self, "mass", mass)
        com = np.array(self.com, dtype=float)
        if com.shape != (3,) or not np.all(np.isfinite(com)):
            raise ValueError("com must be 3 finite numbers (m, link frame)")
        object.__setattr__(self, "com", tuple(float(c) for c in com))
        inertia = np.array(self.inertia, dtype=float)
        if inertia.shape == (3,):
            inertia = np.diag(inertia)
        if inertia.shape != (3, 3) or not np.all(np.isfinite(inertia)):
            raise ValueError("inertia must be a finite 3×3 matrix (or 3 principal moments)")
        if not np.allclose(inertia, inertia.T, atol=1e-12):
            raise ValueError("inertia must be symmetric")
        if np.linalg.eigvalsh(inertia).min() < -1e-12:
            raise ValueError("inertia must be positive semi-definite")
        inertia.setflags(write=False)
        object.__setattr__(self, "inertia", inertia)
        if self.qlim is not None:
            lo, hi = (float(v) for v in self.qlim)
            if math.isnan(lo) or math.isnan(hi) or lo > hi:
                raise ValueError(f"qlim must be (lo, hi) with lo <= hi, got {self.qlim!r}")
            object.__setattr__(self, "qlim", (lo, hi))

    def _key(self) -> tuple[Any, ...]:
        return (
            self.a, self.alpha, self.d, self.offset, self.kind, self.mass, self.com,
            tuple(self.inertia.ravel().tolist()), self.qlim, self.theta, self.name,
        )  # fmt: skip

    def __eq__(self, other: object) -> bool:
        return isinstance(other, DHLink) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    @property
    def is_prismatic(self) -> bool:
        return self.kind == "prismatic"

    def transform(self, q: float, convention: Convention = "standard") -> Float:
        """4×4 transform from frame i-1 to frame i at joint value ``q``."""
        a, b = self.factors(convention)
        j = trans(z_m=q) if self.is_prismatic else rot_z(q)
        return a @ j @ b

    def factors(self, convention: Convention) -> tuple[Float, Float]:
        """Constant (A, B) with ``T_i(q) = A · J(q) · B``; J = Rz(q) or Tz(q)."""
        if convention == "standard":
            a = np.eye(4)
            if self.is_prismatic:
                b = rot_z(self.theta) @ trans(z_m=self.d + self.offset)
            else:
                b = rot_z(self.offset) @ trans(z_m=self.d)
            b = b @ trans(x_m=self.a) @ rot_x(self.alpha)
        elif convention == "modified":
            a = rot_x(self.alpha) @ trans(x_m=self.a)
            if self.is_prismatic:
                a = a @ rot_z(self.theta)
                b = trans(z_m=self.d + self.offset)
            else:
                b = rot_z(self.offset) @ trans(z_m=self.d)
        else:
            raise ValueError(f"convention must be 'standard' or 'modified', got {convention!r}")
        return a, b


@dataclass(frozen=True)
class _Frames:
    """Constant per-joint data derived from the links (computed once per chain)."""

    tree: Float  # (n, 4, 4): joint frame i-1 (world for i=0) to joint frame i at q=0
    b: Float  # (n, 4, 4): joint frame i to link frame i
    prismatic: NDArray[np.bool_]  # (n,)
    mass: Float  # (n,)
    com_j: Float  # (n, 3): centre of mass in joint frame i
    inertia_j: Float  # (n, 3, 3): inertia about the com, joint-frame axes
    tool: Float  # (4, 4): joint frame n-1 to the tool frame


class DHChain:
    """A serial chain of D-H links with base and tool transforms and gravity.

    ``gravity`` (m/s²) is the acceleration vector in the world frame (the frame ``fk`` and
    ``jacobian`` are expressed in); ``base`` is world → frame 0, ``tool`` is frame n → tool.
    ``named`` holds named configurations (``chain.named["stand"]``); ``qz`` is all zeros.
    The chain is immutable: algorithms keep no state on it.
    """

    def __init__(
        self,
        links: Sequence[DHLink],
        convention: Convention = "standard",
        gravity: ArrayLike = (0.0, 0.0, -9.81),
        base: ArrayLike | None = None,
        tool: ArrayLike | None = None,
        *,
        named: Mapping[str, ArrayLike] | None = None,
    ) -> None:
        links = tuple(links)
        if not links:
            raise ValueError("links must hold at least one DHLink")
        for i, link in enumerate(links):
            if not isinstance(link, DHLink):
                raise ValueError(f"links[{i}] must be a DHLink, got {type(link).__name__}")
        if convention not in _CONVENTIONS:
            raise ValueError(f"convention must be 'standard' or 'modified', got {convention!r}")
        g = np.array(gravity, dtype=float)
        if g.shape != (3,) or not np.all(np.isfinite(g)):
            raise ValueError("gravity must be 3 finite numbers (m/s², world frame)")
        g.setflags(write=False)
        self._links = links
        self._convention: Convention = convention
        self._gravity = g
        self._base = _as_transform("base", base)
        self._tool = _as_transform("tool", tool)
        self._base.setflags(write=False)
        self._tool.setflags(write=False)
        self._named: dict[str, Float] = {}
        for key, value in (named or {}).items():
            self._named[key] = self._check_q(value, f"named[{key!r}]")

    # -- description ---------------------------------------------------------------------
    @property
    def links(self) -> tuple[DHLink, ...]:
        return self._links

    @property
    def n(self) -> int:
        """Number of joints."""
        return len(self._links)

    @property
    def convention(self) -> Convention:
        return self._convention

    @property
    def gravity(self) -> Float:
        return self._gravity

    @property
    def base(self) -> Float:
        return self._base

    @property
    def tool(self) -> Float:
        return self._tool

    @property
    def named(self) -> Mapping[str, Float]:
        return dict(self._named)

    @property
    def qz(self) -> Float:
        return np.zeros(self.n)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(link.name or f"q{i + 1}" for i, link in enumerate(self._links))

    @property
    def joint_kinds(self) -> tuple[JointKind, ...]:
        return tuple(link.kind for link in self._links)

    @property
    def qlim(self) -> Float:
        """(n, 2) joint limits; ±inf where a link has none."""
        lim = np.empty((self.n, 2))
        for i, link in enumerate(self._links):
            lim[i] = link.qlim if link.qlim is not None else (-np.inf, np.inf)
        return lim

    @property
    def total_mass(self) -> float:
        return float(sum(link.mass for link in self._links))

    def __repr__(self) -> str:
        kinds = "".join("P" if link.is_prismatic else "R" for link in self._links)
        return f"DHChain(n={self.n}, {kinds}, convention={self._convention!r})"

    def __len__(self) -> int:
        return self.n

    def with_gravity(self, gravity: ArrayLike) -> DHChain:
        """The same chain under another gravity vector."""
        return DHChain(
            self._links, self._convention, gravity, self._base, self._tool, named=self._named
        )

    def with_links(self, links: Sequence[DHLink]) -> DHChain:
        """The same chain (convention, gravity, base, tool) with other links."""
        return DHChain(
            links, self._convention, self._gravity, self._base, self._tool, named=self._named
        )

    # -- checks --------------------------------------------------------------------------
    def _check_q(self, q: ArrayLike, name: str = "q") -> Float:
        arr = np.asarray(q)
        if arr.shape[-1:] != (self.n,) or arr.ndim not in (1, 2):
            raise ValueError(
                f"{name} must have shape ({self.n},) or (T, {self.n}), got {arr.shape}"
            )
        if not np.iscomplexobj(arr):
            arr = arr.astype(float, copy=False)
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be finite")
        return arr

    def within_limits(self, q: ArrayLike, tol: float = 0.0) -> bool:
        """True when every joint of ``q`` (n,) or (T, n) is inside its ``qlim``."""
        arr = self._check_q(q)
        lim = self.qlim
        return bool(np.all(arr >= lim[:, 0] - tol) and np.all(arr <= lim[:, 1] + tol))

    # -- constant per-joint data ---------------------------------------------------------
    @cached_property
    def frames(self) -> _Frames:
        n = self.n
        tree = np.empty((n, 4, 4))
        bs = np.empty((n, 4, 4))
        prev_b = self._base
        for i, link in enumerate(self._links):
            a, b = link.factors(self._convention)
            tree[i] = prev_b @ a
            bs[i] = b
            prev_b = b
        prismatic = np.array([link.is_prismatic for link in self._links])
        mass = np.array([link.mass for link in self._links])
        com_j = np.empty((n, 3))
        inertia_j = np.empty((n, 3, 3))
        for i, link in enumerate(self._links):
            r, p = bs[i, :3, :3], bs[i, :3, 3]
            com_j[i] = r @ np.asarray(link.com) + p
            inertia_j[i] = r @ link.inertia @ r.T
        out = _Frames(tree, bs, prismatic, mass, com_j, inertia_j, bs[-1] @ self._tool)
        for arr in (out.tree, out.b, out.prismatic, out.mass, out.com_j, out.inertia_j, out.tool):
            arr.setflags(write=False)
        return out

    # -- kinematics ----------------------------------------------------------------------
    def _joint_frames(self, q: Float) -> NDArray[Any]:
        """World poses of the joint frames, shape (T, n, 4, 4) for q of shape (T, n)."""
        f = self.frames
        t = q.shape[0]
        out = np.empty((t, self.n, 4, 4), dtype=np.result_type(q, float))
        cur = np.broadcast_to(np.eye(4), (t, 4, 4))
        for i in range(self.n):
            j = np.zeros((t, 4, 4), dtype=out.dtype)
            qi = q[:, i]
            if f.prismatic[i]:
                j[:, 0, 0] = j[:, 1, 1] = j[:, 2, 2] = 1.0
                j[:, 2, 3] = qi
            else:
                c, s = np.cos(qi), np.sin(qi)
                j[:, 0, 0], j[:, 0, 1], j[:, 1, 0], j[:, 1, 1] = c, -s, s, c
                j[:, 2, 2] = 1.0
            j[:, 3, 3] = 1.0
            cur = cur @ f.tree[i] @ j
            out[:, i] = cur
        return out

    def fk_all(self, q: ArrayLike) -> Float:
        """World poses of frames 0..n: (n+1, 4, 4), or (T, n+1, 4, 4) for q of shape (T, n).

        Index 0 is the base frame, index i the D-H frame of link i (tool not applied).
        """
        qa = self._check_q(q)
        batch = qa.ndim == 2
        q2 = qa if batch else qa[None]
        jf = self._joint_frames(q2)
        out = np.empty((q2.shape[0], self.n + 1, 4, 4), dtype=jf.dtype)
        out[:, 0] = self._base
        out[:, 1:] = jf @ self.frames.b
        return out if batch else out[0]

    def fk(self, q: ArrayLike) -> Float:
        """World pose of the tool frame: (4, 4), or (T, 4, 4) for q of shape (T, n)."""
        qa = self._check_q(q)
        batch = qa.ndim == 2
        q2 = qa if batch else qa[None]
        out = self._joint_frames(q2)[:, -1] @ self.frames.tool
        return out if batch else out[0]

    def jacobian(self, q: ArrayLike, frame: Literal["world", "base", "tool"] = "world") -> Float:
        """Geometric Jacobian (6, n): rows vx, vy, vz, wx, wy, wz of the tool-frame origin.

        Expressed in the world frame (the frame of ``fk``; the base frame when ``base`` is
        the identity), or with ``frame="base"`` / ``"tool"`` in those frames' axes.
        (T, n) input gives (T, 6, n).
        """
        if frame not in ("world", "base", "tool"):
            raise ValueError(f"frame must be 'world', 'base' or 'tool', got {frame!r}")
        qa = self._check_q(q)
        batch = qa.ndim == 2
        q2 = qa if batch else qa[None]
        jf = self._joint_frames(q2)
        tip = (jf[:, -1] @ self.frames.tool)[:, :3, 3]
        z = jf[:, :, :3, 2]  # (T, n, 3) joint axes in world
        o = jf[:, :, :3, 3]
        jac = np.zeros((q2.shape[0], 6, self.n), dtype=jf.dtype)
        pris = self.frames.prismatic
        rev = ~pris
        jac[:, :3, rev] = np.cross(z[:, rev], tip[:, None, :] - o[:, rev]).transpose(0, 2, 1)
        jac[:, 3:, rev] = z[:, rev].transpose(0, 2, 1)
        jac[:, :3, pris] = z[:, pris].transpose(0, 2, 1)
        if frame != "world":
            r = self._base[:3, :3] if frame == "base" else None
            rt = (
                np.broadcast_to(r.T, (q2.shape[0], 3, 3))
                if r is not None
                else (jf[:, -1] @ self.frames.tool)[:, :3, :3].transpose(0, 2, 1)
            )
            jac = np.concatenate([rt @ jac[:, :3], rt @ jac[:, 3:]], axis=1)
        return jac if batch else jac[0]

    def ik(
        self,
        target: ArrayLike,
        q0: ArrayLike | None = None,
        *,
        position_only: bool | None = None,
        tol: float = 1e-9,
        max_iter: int = 300,
        restarts: int = 20,
        seed: int = 0,
    ) -> Float:
        """Joint values placing the tool at ``target`` (4×4 pose, or a 3-vector position).

        Damped least squares with joint limits; raises ``IKError`` (a ValueError) when no
        solution within ``tol`` is found. See ``therapy.kinematics.ik_dls`` for details.
        """
        from therapy.kinematics._ik import ik_dls

        return ik_dls(
            self,
            target,
            q0,
            position_only=position_only,
            tol=tol,
            max_iter=max_iter,
            restarts=restarts,
            seed=seed,
        ).q

    def ik_result(self, target: ArrayLike, q0: ArrayLike | None = None, **kw: Any) -> IKResult:
        """Like ``ik`` but returns the full ``IKResult`` (q, residual, iterations)."""
        from therapy.kinematics._ik import ik_dls

        return ik_dls(self, target, q0, **kw)

    # -- dynamics (thin wrappers over therapy.dynamics) -----------------------------------
    def inverse_dynamics(self, q: ArrayLike, qd: ArrayLike, qdd: ArrayLike) -> Float:
        """Joint torques/forces (N·m or N) by RNEA; (n,) or vectorised (T, n)."""
        from therapy.dynamics import rnea

        return rnea(self, q, qd, qdd)

    def mass_matrix(self, q: ArrayLike) -> Float:
        """Joint-space inertia M(q): (n, n) or (T, n, n)."""
        from therapy.dynamics import mass_matrix

        return mass_matrix(self, q)

    def gravity_torque(self, q: ArrayLike) -> Float:
        """Torque that holds the chain still against gravity: inverse_dynamics(q, 0, 0)."""
        from therapy.dynamics import gravity_torque

        return gravity_torque(self, q)

    def coriolis_matrix(self, q: ArrayLike, qd: ArrayLike) -> Float:
        """Coriolis/centrifugal matrix C(q, qd) with C·qd the velocity torques, Ṁ−2C skew."""
        from therapy.dynamics import coriolis_matrix

        return coriolis_matrix(self, q, qd)

    def forward_dynamics(self, q: ArrayLike, qd: ArrayLike, tau: ArrayLike) -> Float:
        """Joint accelerations from torques: M⁻¹ (tau − C·qd − g)."""
        from therapy.dynamics import forward_dynamics

        return forward_dynamics(self, q, qd, tau)

    def tool_wrench_torque(self, q: ArrayLike, wrench: ArrayLike) -> Float:
        """Joint torques Jᵀ w from a wrench (force, moment; world axes) acting on the tool."""
        from therapy.dynamics import tool_wrench_torque

        return tool_wrench_torque(self, q, wrench)

    def kinetic_energy(self, q: ArrayLike, qd: ArrayLike) -> Float:
        """½ qdᵀ M qd in joules; scalar array or (T,)."""
        from therapy.dynamics import kinetic_energy

        return kinetic_energy(self, q, qd)

    def potential_energy(self, q: ArrayLike) -> Float:
        """−Σ m_i g·p_com,i in joules (zero at the world origin); scalar array or (T,)."""
        from therapy.dynamics import potential_energy

        return potential_energy(self, q)

    def com_positions(self, q: ArrayLike) -> Float:
        """World positions of the links' centres of mass: (n, 3) or (T, n, 3)."""
        qa = self._check_q(q)
        batch = qa.ndim == 2
        q2 = qa if batch else qa[None]
        jf = self._joint_frames(q2)
        c = self.frames.com_j
        out = np.einsum("tnij,nj->tni", jf[:, :, :3, :3], c) + jf[:, :, :3, 3]
        return out if batch else out[0]
