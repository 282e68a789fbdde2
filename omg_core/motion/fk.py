"""Batched forward kinematics in torch for a floating-base tree of hinge joints.

The tree's parameters (body offsets and orientations, joint axes and anchors,
parent links) are read from a compiled ``mujoco.MjModel``, so any MJCF with the
G1's joint tree works, whatever its geometry or inertias. Results equal
MuJoCo's ``mj_kinematics`` (``xpos``/``xquat``) up to floating-point rounding.

How it is computed (and why it is fast):

- Every body carries a *joint frame* ``F_b = R_b · Q_b``: its rotation turned
  by a constant ``Q_b`` so that the body's hinge axis is the frame's z axis.
  Then ``F_b = F_parent · G_b · Rz(θ_b)`` with a constant 3×3 ``G_b``, and a
  z-rotation only mixes two columns: ``F_b[:, 0] = cos θ · M0 + sin θ · M1``,
  ``F_b[:, 1] = cos θ · M1 − sin θ · M0``, ``F_b[:, 2] = M2`` (``M = F_parent G_b``).
- ``Q_b`` is free up to turns about the hinge axis, and those turns are chosen
  (at construction, by counting kernels) to make ``G_b`` sparse: a turn of the
  child's frame mixes ``G_b``'s first two columns, a turn ``ψ`` of the stored
  parent frame its first two rows. The latter is paid for by adding the constant
  ``ψ`` to the parent's joint angle before sin/cos (``F_p Rz(θ) Rz(ψ) =
  F_p Rz(θ + ψ)``), so each body turns its own frame for its children. With
  both, ``G_b`` is a permutation wherever the joint axes meet at right angles
  (every G1 joint but the shoulder pitch, whose axis is tilted) and a rotation
  about x elsewhere, so ``M``'s columns are mostly the parent's columns
  themselves, not copies. Constant matrices are applied as scalar-weighted sums
  that skip exact zeros. A body then costs four fused kernels for its rotation
  and at most three for its position, each over a contiguous ``(3, N)`` tensor.
- Frame columns that nothing reads are not computed: leaves' frames (unless
  orientations are requested), and e.g. a wrist's second-to-last frame, whose
  only reader is its leaf child's offset, needs one column (two kernels, not
  four). The G1's 30 positions take ~180 kernels in all.
- Tensors are component-major with the batch last, so every kernel streams
  over contiguous memory, and the per-kernel working set stays cache-sized.
  The Python loop runs over the tree's bodies (29 for the G1); each step is
  vectorized over the whole batch (chunked on CPU for very large batches).
- Without autograd (the common inference case) every kernel writes into
  preallocated memory: the outputs, or a workspace of a few frames whose slots
  are recycled as soon as no live frame refers to them (a schedule fixed at
  construction), so no temporaries are allocated per body. With autograd the
  same steps run out of place, so that backward sees every intermediate.

Works for any batch shape, float32/float64 and any device, and is
differentiable with respect to ``qpos``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import torch
from torch import Tensor

from omg_core.errors import ConfigError
from omg_core.motion.rotations import matrix_to_quat

__all__ = ["ForwardKinematics", "RobotModelError"]

# Frames per chunk on CPU (measured best on 2 Sapphire Rapids cores). Each kernel touches a few (3, chunk)
# tensors (~200 KB in float64), which stay cache-resident; larger batches are split into chunks.
DEFAULT_CPU_CHUNK = 16384

# A weighted sum of parent columns: ((column index, weight), ...).
_Terms = tuple[tuple[int, float], ...]


class RobotModelError(ConfigError):
    """A robot description (MJCF) cannot be used: it does not compile or lacks the expected tree."""


@dataclass(frozen=True)
class _BodyPlan:
    """Precomputed evaluation steps for one tree body (all constants are Python floats)."""

    parent: int  # tree index of the parent, -1 = the floating root
    joint: int  # row in the joint-angle table, -1 = welded body
    frame_terms: tuple[
        _Terms, _Terms, _Terms
    ]  # M = F_parent · G as weighted sums of parent columns
    flip: float  # +1, or -1 when the frame's z axis is the negated hinge axis (angle sign flips)
    angle_offset: float  # added to the joint angle before sin/cos (0 = none): the frame turn about z
    offset_terms: (
        _Terms  # x_b - x_parent (at θ = 0) as a weighted sum of parent columns
    )
    anchor_xy: tuple[
        float, float
    ]  # hinge anchor (joint frame x, y); nonzero moves the body with θ
    rotation_terms: tuple[
        _Terms, _Terms, _Terms
    ]  # R_b = F_b · Q_bᵀ as weighted sums of F_b's columns


# A frame column's place in the workspace: (slot, column).
_ColumnRefs = tuple[tuple[int, int], tuple[int, int], tuple[int, int]]


@dataclass(frozen=True)
class _Step:
    """Workspace bookkeeping for one tree body in the no-autograd path."""

    parent_refs: _ColumnRefs  # the parent's frame columns
    own: int  # slot receiving this body's new frame columns, -1 = none computed
    # Which of them are computed (the others are never read).
    own_cols: tuple[bool, bool, bool]
    frame_refs: _ColumnRefs | None  # this body's frame columns (None = not needed)
    write_rotation: bool  # the body's world rotation is an output


@dataclass(frozen=True)
class _Schedule:
    steps: tuple[_Step, ...]
    num_slots: int  # frames the workspace holds at once
    scratch: int  # slot for generic M columns, -1 = none needed


def _is_unit(terms: _Terms) -> bool:
    """A single column taken as is."""
    return len(terms) == 1 and terms[0][1] == 1.0


def _combine_into(out: Tensor, cols: Sequence[Tensor], terms: _Terms) -> Tensor:
    """out = Σ weight · cols[index], without allocating."""
    if not terms:
        return out.zero_()
    (k0, w0), rest = terms[0], terms[1:]
    if w0 == 1.0:
        out.copy_(cols[k0])
    else:
        torch.mul(cols[k0], w0, out=out)
    for k, w in rest:
        out.add_(cols[k], alpha=w)
    return out


def _quat_to_matrix_np(quat: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=np.float64))
    return mat.reshape(3, 3)


def _axis_frame(axis: np.ndarray) -> np.ndarray:
    """A rotation whose z column is ``axis`` (unit); a signed permutation when ``axis`` is a coordinate axis."""
    k = int(np.argmax(np.abs(axis)))
    if np.count_nonzero(axis) == 1:
        frame = np.zeros((3, 3))
        frame[:, 2] = np.sign(axis[k]) * np.eye(3)[k]
        frame[:, 0] = np.eye(3)[(k + 1) % 3]
        frame[:, 1] = np.cross(frame[:, 2], frame[:, 0])
        return frame
    helper = np.eye(3)[int(np.argmin(np.abs(axis)))]
    x = helper - helper.dot(axis) * axis
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(axis, x), axis], axis=1)


def _terms(column: np.ndarray) -> _Terms:
    """Nonzero entries of a constant column as (index, weight) pairs."""
    return tuple((k, float(column[k])) for k in range(3) if column[k] != 0.0)


# Constants closer than this to 0 or ±1 are taken as exact (rounding of the frame choice, not geometry).
_SNAP = 1e-14


def _snap(mat: np.ndarray) -> np.ndarray:
    out = np.where(np.abs(mat) < _SNAP, 0.0, mat)
    return np.where(np.abs(np.abs(out) - 1.0) < _SNAP, np.sign(out), out)


def _rot_z(cos: float, sin: float) -> np.ndarray:
    return np.array([[cos, -sin, 0.0], [sin, cos, 0.0], [0.0, 0.0, 1.0]])


def _mixing_cost(g: np.ndarray) -> int:
    """Kernels that M = F_parent · G costs: none for a column equal to a parent column, else one per term."""
    return sum(
        0 if _is_unit(terms) else len(terms)
        for terms in (_terms(g[:, k]) for k in range(3))
    )


def _unit_xy(x: float, y: float) -> tuple[float, float] | None:
    r = math.hypot(x, y)
    return None if r < _SNAP else (x / r, y / r)


def _hinge_mixing(
    n: np.ndarray, anchored: bool
) -> tuple[np.ndarray, float, tuple[float, float]]:
    """Flip and turn of a hinge's frame: ``(G, flip, (cos φ, sin φ))`` with ``G = N · diag(1, f, f) · Rz(φ)``.

    ``N = Q_parentᵀ R_body A`` with ``A`` the axis frame. The flip makes G's z column point
    upwards (a unit column stays +1, free); φ, a turn of the frame about the hinge axis, is chosen
    from a few candidates to make G as sparse as possible: zeroing G[2, 0] makes G a rotation
    about x (two dense columns) when the parent's frame was turned to suit it, and a permutation
    when the axes meet at right angles. An anchored hinge keeps φ ∈ {0, π} (its anchor stays put).
    """
    flip = (
        -1.0
        if n[2, 2] < -_SNAP or (abs(n[2, 2]) <= _SNAP and n[:, 2].sum() < 0)
        else 1.0
    )
    n_f = n @ np.diag([1.0, flip, flip])
    bases = [(1.0, 0.0)]  # ties keep the plain frame (no angle offset)
    if not anchored:
        for cs in (_unit_xy(n_f[2, 1], -n_f[2, 0]), _unit_xy(n_f[0, 0], -n_f[1, 0])):
            if cs is not None:
                bases.append(cs)
    candidates = [cs for c, s in bases for cs in ((c, s), (-c, -s))]
    scored = [
        (_mixing_cost(_snap(n_f @ _rot_z(*cs))), k) for k, cs in enumerate(candidates)
    ]
    turn = candidates[min(scored)[1]]
    return _snap(n_f @ _rot_z(*turn)), flip, turn


def _combine(cols: Sequence[Tensor], terms: _Terms) -> Tensor:
    """Σ weight · cols[index]; a single unit-weight term is returned as is (no copy)."""
    if not terms:
        return torch.zeros_like(cols[0])
    (k0, w0), rest = terms[0], terms[1:]
    if not rest:
        return cols[k0] if w0 == 1.0 else cols[k0] * w0
    # Accumulate in place into a fresh tensor: fewer allocations, and add_ keeps autograd intact.
    (k1, w1), rest = rest[0], rest[1:]
    out = torch.add(cols[k0] * w0 if w0 != 1.0 else cols[k0], cols[k1], alpha=w1)
    for k, w in rest:
        out.add_(cols[k], alpha=w)
    return out


# The root rotation's entries, column-major (column, row), as base + scale · (p[first] + sign · p[second])
# over the quaternion products p[4 a + b] = q_a q_b (w, x, y, z = 0..3), e.g. R00 = 1 - 2 (yy + zz).
_W, _X, _Y, _Z = range(4)
_ROOT_FIRST = tuple(
    4 * a + b
    for a, b in (
        (_Y, _Y),
        (_X, _Y),
        (_X, _Z),
        (_X, _Y),
        (_X, _X),
        (_Y, _Z),
        (_X, _Z),
        (_Y, _Z),
        (_X, _X),
    )
)
_ROOT_SECOND = tuple(
    4 * a + b
    for a, b in (
        (_Z, _Z),
        (_W, _Z),
        (_W, _Y),
        (_W, _Z),
        (_Z, _Z),
        (_W, _X),
        (_W, _Y),
        (_W, _X),
        (_Y, _Y),
    )
)
_ROOT_SIGN = (1.0, 1.0, -1.0, -1.0, 1.0, 1.0, 1.0, -1.0, 1.0)
_ROOT_SCALE = (-2.0, 2.0, 2.0, 2.0, -2.0, 2.0, 2.0, 2.0, -2.0)
_ROOT_BASE = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


def _root_frame(quat: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Rotation matrix columns, 3 x (3 rows, N), of root quaternions given as rows (4, N) wxyz."""
    w, x, y, z = quat.unbind(0)
    inv_norm = (
        (w * w + x * x + y * y + z * z).clamp_min(1e-24).rsqrt()
    )  # normalize, as MuJoCo does
    w, x, y, z = w * inv_norm, x * inv_norm, y * inv_norm, z * inv_norm
    xx, yy, zz, xy, xz, yz, wx, wy, wz = (
        x * x,
        y * y,
        z * z,
        x * y,
        x * z,
        y * z,
        w * x,
        w * y,
        w * z,
    )
    return (
        torch.stack([1 - 2 * (yy + zz), 2 * (xy + wz), 2 * (xz - wy)]),
        torch.stack([2 * (xy - wz), 1 - 2 * (xx + zz), 2 * (yz + wx)]),
        torch.stack([2 * (xz + wy), 2 * (yz - wx), 1 - 2 * (xx + yy)]),
    )


class ForwardKinematics:
    """Batched FK: qpos ``(..., 7 + J)`` -> world positions / orientations of the output bodies.

    Build it with :meth:`from_mjmodel`. ``qpos`` is ``[root xyz, root quat wxyz,
    J hinge angles in joint_names order]``; the root quaternion need not be
    normalized (it is, as MuJoCo does). The computation follows the input's
    device and dtype; there is no state to move.
    """

    def __init__(
        self,
        *,
        body_names: Sequence[str],
        joint_names: Sequence[str],
        tree_parent: Sequence[int],
        tree_joint: Sequence[int],
        body_pos: np.ndarray,
        body_quat: np.ndarray,
        joint_axis: np.ndarray,
        joint_pos: np.ndarray,
        output_index: Sequence[int],
        chunk_size: int = DEFAULT_CPU_CHUNK,
    ) -> None:
        """Low-level constructor; prefer :meth:`from_mjmodel`.

        The tree has ``M`` bodies besides the floating root (node ``-1``):
        ``tree_parent[i]`` is body ``i``'s parent (``-1`` = root; parents come
        before children), ``tree_joint[i]`` the index into ``joint_names`` of
        its hinge (``-1`` = welded). ``body_pos``/``body_quat`` ``(M, 3)``/``(M, 4)``
        are offsets in the parent frame (MuJoCo's ``body_pos``/``body_quat``),
        ``joint_axis``/``joint_pos`` ``(M, 3)`` are in the body frame.
        ``output_index`` selects the returned bodies (``-1`` = the root).
        """
        num_tree = len(tree_parent)
        if not (
            len(tree_joint)
            == num_tree
            == len(body_pos)
            == len(body_quat)
            == len(joint_axis)
            == len(joint_pos)
        ):
            raise ValueError("tree arrays must all have one row per tree body")
        if len(output_index) != len(body_names):
            raise ValueError("output_index needs one entry per output body name")
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        self.body_names: tuple[str, ...] = tuple(body_names)
        self.joint_names: tuple[str, ...] = tuple(joint_names)
        self.qpos_dim = 7 + len(self.joint_names)
        self.chunk_size = int(chunk_size)

        parent = [int(p) for p in tree_parent]
        for i, p in enumerate(parent):
            if p >= i:
                raise ValueError("tree bodies must be ordered parents first")
        has_child = [False] * num_tree
        for p in parent:
            if p >= 0:
                has_child[p] = True

        hinge_joints = sorted({int(j) for j in tree_joint if j >= 0})
        joint_row = {j: row for row, j in enumerate(hinge_joints)}
        cols = [7 + j for j in hinge_joints]  # qpos column of each joint-angle row
        self._joint_cols = torch.tensor(cols, dtype=torch.long)
        # Consecutive qpos columns (the usual case) are read as a slice instead of a gather.
        consecutive = bool(cols) and cols == list(range(cols[0], cols[-1] + 1))
        self._joint_slice = slice(cols[0], cols[-1] + 1) if consecutive else None

        children: list[list[int]] = [[] for _ in range(num_tree)]
        for i, p in enumerate(parent):
            if p >= 0:
                children[p].append(i)
        rot_bodies = [_quat_to_matrix_np(q) for q in body_quat]
        axes = [
            np.asarray(a, dtype=np.float64) / (np.linalg.norm(a) or 1.0)
            for a in joint_axis
        ]
        anchored = [
            tree_joint[i] >= 0 and bool(np.any(np.asarray(joint_pos[i]) != 0.0))
            for i in range(num_tree)
        ]

        def mixing(
            q_parent: np.ndarray, i: int
        ) -> tuple[np.ndarray, float, tuple[float, float]]:
            return _hinge_mixing(
                q_parent.T @ rot_bodies[i] @ _axis_frame(axes[i]), anchored[i]
            )

        def offset_in(q_parent: np.ndarray, i: int) -> np.ndarray:
            offset = q_parent.T @ np.asarray(body_pos[i], dtype=np.float64)
            return np.where(np.abs(offset) < 1e-15, 0.0, offset)

        def children_cost(q_body: np.ndarray, kids: list[int]) -> int:
            """Kernels the children cost under the frame ``q_body``, with the frame columns they read."""
            kernels, read = 0, set()
            for c in kids:
                offset_terms = _terms(offset_in(q_body, c))
                kernels += max(1, len(offset_terms))
                read.update(k for k, _ in offset_terms)
                if has_child[c] or anchored[c]:
                    g = mixing(q_body, c)[0]
                    kernels += _mixing_cost(g)
                    read.update(int(k) for k in np.flatnonzero(g.any(axis=1)))
            return kernels + 2 * len(read - {2})  # a column beyond z: two kernels

        plans: list[_BodyPlan] = []
        joint_frames: list[np.ndarray] = []  # Q_b per tree body
        for i in range(num_tree):
            q_parent = np.eye(3) if parent[i] < 0 else joint_frames[parent[i]]
            offset = offset_in(q_parent, i)  # in the parent's joint frame
            flip, angle_offset = 1.0, 0.0
            anchor_xy = (0.0, 0.0)
            joint = -1
            if tree_joint[i] < 0:
                # Welded: pick Q_b = R_bodyᵀ Q_parent so that F_b = F_parent (G = I, no work).
                q_body = rot_bodies[i].T @ q_parent
                frame_g = np.eye(3)
            else:
                joint = joint_row[int(tree_joint[i])]
                frame_g, flip, (cos_phi, sin_phi) = mixing(q_parent, i)
                axis_frame = _axis_frame(axes[i]) @ np.diag([1.0, flip, flip])
                # The stored frame Q_b = A Rz(ψ) may turn further about the axis (by ψ - φ, added to
                # the angle) to make the children's G sparse; with children welded or anchored it stays.
                turns = [(cos_phi, sin_phi)]
                if (
                    not anchored[i]
                    and children[i]
                    and all(tree_joint[c] >= 0 for c in children[i])
                ):
                    for c in children[i]:
                        # The child's axis in this frame.
                        g = axis_frame.T @ rot_bodies[c] @ axes[c]
                        for cs in (_unit_xy(g[1], -g[0]), _unit_xy(g[0], g[1])):
                            if cs is not None:
                                turns += [cs, (-cs[0], -cs[1])]

                costs = [
                    children_cost(_snap(axis_frame @ _rot_z(*turn)), children[i])
                    for turn in turns
                ]
                # The cheapest turn; ties keep ψ = φ (no angle offset).
                cos_psi, sin_psi = turns[costs.index(min(costs))]
                q_body = _snap(axis_frame @ _rot_z(cos_psi, sin_psi))
                offset_angle = math.atan2(sin_psi, cos_psi) - math.atan2(
                    sin_phi, cos_phi
                )
                offset_angle = math.remainder(offset_angle, 2.0 * math.pi)
                angle_offset = flip * offset_angle if abs(offset_angle) > 1e-15 else 0.0
                anchor = q_body.T @ np.asarray(joint_pos[i], dtype=np.float64)
                anchor_xy = (float(anchor[0]), float(anchor[1]))
            joint_frames.append(q_body)
            plans.append(
                _BodyPlan(
                    parent=parent[i],
                    joint=joint,
                    frame_terms=(
                        _terms(frame_g[:, 0]),
                        _terms(frame_g[:, 1]),
                        _terms(frame_g[:, 2]),
                    ),
                    flip=flip,
                    angle_offset=angle_offset,
                    offset_terms=_terms(offset),
                    anchor_xy=anchor_xy,
                    # R_b = F_b Q_bᵀ: column c of R_b = Σ_j Q_b[c, j] F_b[:, j].
                    rotation_terms=(
                        _terms(q_body[0]),
                        _terms(q_body[1]),
                        _terms(q_body[2]),
                    ),
                )
            )
        self._plans = tuple(plans)
        self._has_child = tuple(has_child)
        # Frames are dropped after their last child is evaluated, so temporaries stay few and cache-hot.
        last_child: dict[int, int] = {}
        for i, p in enumerate(parent):
            if p >= 0:
                last_child[p] = i
        release: list[list[int]] = [[] for _ in range(num_tree)]
        for p, i in last_child.items():
            release[i].append(p)
        self._release_after = tuple(tuple(r) for r in release)
        self._output_index = tuple(int(i) for i in output_index)
        self._output_set = frozenset(self._output_index)
        self._output_slot = {
            body: slot for slot, body in enumerate(self._output_index)
        }  # first slot per body
        self._needs_negated = any(p.flip < 0 for p in plans)
        # Joint-angle rows turned by a constant before sin/cos: (row, offset), and all rows as a column.
        self._angle_offsets = tuple(
            (p.joint, p.angle_offset) for p in plans if p.angle_offset != 0.0
        )
        offsets = np.zeros((len(cols), 1))
        for row, value in self._angle_offsets:
            offsets[row, 0] = value
        self._angle_offset_column = offsets  # (J, 1)
        self._tree_names: tuple[str, ...] = ()
        self._root_table_cache: dict[
            tuple[torch.device, torch.dtype], tuple[Tensor, ...]
        ] = {}
        self._schedules = (
            self._schedule(want_rotations=False),
            self._schedule(want_rotations=True),
        )

    def _schedule(self, want_rotations: bool) -> _Schedule:
        """Assign workspace slots to frames for the no-autograd path (a dry run of the evaluation order).

        A slot holds one frame's three (3, N) columns. A frame column that equals a parent column
        (unit-weight permutation terms) refers to the parent's slot instead of being copied, so a slot
        is recycled only when no live frame refers to it any more. Recycling keeps the workspace a
        few frames large, hence cache-resident.
        """
        num_tree = len(self._plans)
        refcount: dict[int, int] = {
            0: 1 << 30
        }  # slot 0: the root frame, alive throughout
        free: list[int] = []
        num_slots = 1
        # A scratch slot for generic (non-permutation) M columns, consumed within one body's step.
        needs_scratch = any(
            not _is_unit(t)
            for p in self._plans
            if p.joint >= 0
            for t in p.frame_terms[:2]
        )
        scratch = num_slots if needs_scratch else -1
        if needs_scratch:
            refcount[scratch] = 1 << 30
            num_slots += 1
        root_refs: _ColumnRefs = ((0, 0), (0, 1), (0, 2))
        refs: list[_ColumnRefs | None] = [None] * num_tree
        steps: list[_Step] = []

        def acquire(col_refs: _ColumnRefs) -> None:
            for slot in {s for s, _ in col_refs}:
                refcount[slot] = refcount.get(slot, 0) + 1

        def release(col_refs: _ColumnRefs) -> None:
            for slot in {s for s, _ in col_refs}:
                refcount[slot] -= 1
                if refcount[slot] == 0:
                    free.append(slot)

        needed = self._needed_columns(want_rotations)
        for i, plan in enumerate(self._plans):
            parent_refs = root_refs if plan.parent < 0 else refs[plan.parent]
            assert parent_refs is not None
            is_output = i in self._output_set
            need_frame = bool(needed[i])
            own = -1
            frame_refs: _ColumnRefs | None = None
            if plan.joint < 0:
                frame_refs = parent_refs if need_frame else None
            elif need_frame:
                if free:
                    own = free.pop()
                else:
                    own, num_slots = num_slots, num_slots + 1
                m2 = plan.frame_terms[2]
                col2 = parent_refs[m2[0][0]] if _is_unit(m2) else (own, 2)
                frame_refs = ((own, 0), (own, 1), col2)
            if frame_refs is not None:
                acquire(frame_refs)
            refs[i] = frame_refs
            steps.append(
                _Step(
                    parent_refs=parent_refs,
                    own=own,
                    own_cols=(
                        0 in needed[i],
                        1 in needed[i],
                        2 in needed[i] and not _is_unit(plan.frame_terms[2]),
                    ),
                    frame_refs=frame_refs,
                    write_rotation=want_rotations and is_output,
                )
            )
            for done in self._release_after[i]:
                done_refs = refs[done]
                if done_refs is not None:
                    release(done_refs)
                refs[done] = None
            if frame_refs is not None and not self._has_child[i]:
                # A leaf's frame only feeds its rotation output, written in this step.
                release(frame_refs)
                refs[i] = None
        return _Schedule(steps=tuple(steps), num_slots=num_slots, scratch=scratch)

    def _needed_columns(self, want_rotations: bool) -> list[set[int]]:
        """Per tree body: the columns of its frame that anything reads (children, rotation outputs).

        A frame column that nothing reads is not computed: a chain's last frame often feeds only
        its leaf child's offset, which may need a single column.
        """
        needed: list[set[int]] = [set() for _ in self._plans]
        for i in reversed(range(len(self._plans))):
            plan = self._plans[i]
            if want_rotations and i in self._output_set:
                needed[i] = {0, 1, 2}
            if plan.parent < 0:
                continue
            into = needed[plan.parent]
            into.update(k for k, _ in plan.offset_terms)
            if plan.joint < 0:
                into.update(needed[i])  # a welded body's frame is its parent's
                continue
            m_cols = set()
            if needed[i] & {0, 1} or plan.anchor_xy != (0.0, 0.0):
                m_cols |= {0, 1}
            if 2 in needed[i]:
                m_cols.add(2)
            for m in m_cols:
                into.update(k for k, _ in plan.frame_terms[m])
        return needed

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_mjmodel(
        cls,
        model: mujoco.MjModel,
        body_names: Sequence[str],
        joint_names: Sequence[str],
        *,
        source: str | Path | None = None,
        chunk_size: int = DEFAULT_CPU_CHUNK,
    ) -> ForwardKinematics:
        """Extract the kinematic tree of ``body_names`` from a compiled model.

        The bodies must hang from one floating root (a child of the world with a
        free joint); every other body on the way to an output body must have one
        hinge joint named in ``joint_names`` or no joint (welded). ``source``
        names the MJCF in error messages.
        """
        where = f"robot model {source}" if source is not None else "robot model"
        joint_slot = {name: i for i, name in enumerate(joint_names)}
        body_ids = [
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
            for name in body_names
        ]
        missing = [name for name, bid in zip(body_names, body_ids) if bid < 0]
        if missing:
            raise RobotModelError(f"{where}: missing bodies {missing}")

        # Every ancestor (below the world) of an output body belongs to the tree.
        tree_set: set[int] = set()
        for bid in body_ids:
            while bid != 0 and bid not in tree_set:
                tree_set.add(bid)
                bid = int(model.body_parentid[bid])
        roots = sorted(b for b in tree_set if model.body_parentid[b] == 0)
        if len(roots) != 1:
            names = [
                mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in roots
            ]
            raise RobotModelError(
                f"{where}: the bodies must hang from one floating root, found roots {names}"
            )
        root = roots[0]
        root_name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, root)
        if (
            model.body_jntnum[root] != 1
            or model.jnt_type[model.body_jntadr[root]] != mujoco.mjtJoint.mjJNT_FREE
        ):
            raise RobotModelError(
                f"{where}: root body {root_name!r} needs exactly one free joint"
            )

        tree = sorted(tree_set - {root})  # MuJoCo numbers parents before children
        tree_index = {b: i for i, b in enumerate(tree)}
        tree_parent: list[int] = []
        tree_joint: list[int] = []
        joint_axis = np.zeros((len(tree), 3))
        joint_pos = np.zeros((len(tree), 3))
        for i, bid in enumerate(tree):
            bname = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, bid)
            pid = int(model.body_parentid[bid])
            tree_parent.append(-1 if pid == root else tree_index[pid])
            njnt = int(model.body_jntnum[bid])
            if njnt == 0:
                tree_joint.append(-1)
                continue
            jid = int(model.body_jntadr[bid])
            jname = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, jid)
            if njnt > 1 or model.jnt_type[jid] != mujoco.mjtJoint.mjJNT_HINGE:
                raise RobotModelError(
                    f"{where}: body {bname!r} must have a single hinge joint (found {njnt} joint(s))"
                )
            if jname not in joint_slot:
                raise RobotModelError(
                    f"{where}: body {bname!r} has joint {jname!r}, not one of the expected joints"
                )
            tree_joint.append(joint_slot[jname])
            joint_axis[i] = model.jnt_axis[jid]
            joint_pos[i] = model.jnt_pos[jid]
        fk = cls(
            body_names=body_names,
            joint_names=joint_names,
            tree_parent=tree_parent,
            tree_joint=tree_joint,
            body_pos=np.asarray(model.body_pos[tree], dtype=np.float64),
            body_quat=np.asarray(model.body_quat[tree], dtype=np.float64),
            joint_axis=joint_axis,
            joint_pos=joint_pos,
            output_index=[-1 if b == root else tree_index[b] for b in body_ids],
            chunk_size=chunk_size,
        )
        fk._tree_names = tuple(
            mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in tree
        )
        return fk

    # ------------------------------------------------------------------ evaluation
    def positions(self, qpos: Tensor) -> Tensor:
        """World positions ``(..., B, 3)`` of the output bodies.

        Like all outputs here, a view of a batch-last buffer: not contiguous (``.contiguous()``
        copies it if an API needs that; torch and numpy operations accept it as is).
        """
        return self._run(qpos, want_rotations=False)[0]

    __call__ = positions

    def transforms(self, qpos: Tensor) -> tuple[Tensor, Tensor]:
        """World positions ``(..., B, 3)`` and rotation matrices ``(..., B, 3, 3)`` of the output bodies."""
        pos, rot = self._run(qpos, want_rotations=True)
        assert rot is not None
        return pos, rot

    def poses(self, qpos: Tensor) -> tuple[Tensor, Tensor]:
        """World positions ``(..., B, 3)`` and unit quaternions wxyz ``(..., B, 4)`` (w >= 0)."""
        pos, rot = self.transforms(qpos)
        return pos, matrix_to_quat(rot)

    def _run(self, qpos: Tensor, want_rotations: bool) -> tuple[Tensor, Tensor | None]:
        if not isinstance(qpos, Tensor):
            raise TypeError(f"qpos must be a torch.Tensor, got {type(qpos).__name__}")
        if not qpos.is_floating_point():
            raise TypeError(f"qpos must be a floating-point tensor, got {qpos.dtype}")
        if qpos.shape[-1:] != (self.qpos_dim,):
            raise ValueError(
                f"qpos must have shape (..., {self.qpos_dim}), got {tuple(qpos.shape)}"
            )
        batch_shape = qpos.shape[:-1]
        num_out = len(self.body_names)
        flat = qpos.reshape(-1, self.qpos_dim)  # (..., Q) -> (N, Q)
        n = flat.shape[0]
        chunk = self.chunk_size if flat.device.type == "cpu" else max(n, 1)
        if not (torch.is_grad_enabled() and flat.requires_grad):
            pos_bcn, rot_bccn = self._evaluate_into(
                flat, want_rotations, min(chunk, max(n, 1))
            )
            pos = pos_bcn.permute(2, 0, 1).reshape(
                batch_shape + (num_out, 3)
            )  # (B, 3, N) -> (..., B, 3)
            if rot_bccn is None:
                return pos, None
            # (B, 3 cols, 3 rows, N) -> (N, B, 3 rows, 3 cols) -> (..., B, 3, 3)
            return pos, rot_bccn.permute(3, 0, 2, 1).reshape(
                batch_shape + (num_out, 3, 3)
            )
        parts = [
            self._evaluate(flat[lo : lo + chunk], want_rotations)
            for lo in range(0, n, chunk)
        ]
        if not parts:
            empty = flat.new_zeros(num_out, 3, 0)
            parts = [
                (empty, flat.new_zeros(num_out, 3, 3, 0) if want_rotations else None)
            ]
        # Results are component-major with the batch last; the batch-first outputs are views of them
        # (a transposing copy would cost as much as the FK itself).
        pos = (
            parts[0][0] if len(parts) == 1 else torch.cat([p for p, _ in parts], dim=-1)
        )  # (B, 3, N)
        pos = pos.permute(2, 0, 1).reshape(
            batch_shape + (num_out, 3)
        )  # (B, 3, N) -> (N, B, 3) -> (..., B, 3)
        if not want_rotations:
            return pos, None
        rots = [r for _, r in parts if r is not None]
        rot = (
            rots[0] if len(rots) == 1 else torch.cat(rots, dim=-1)
        )  # (B, 3 cols, 3 rows, N)
        # (B, 3 cols, 3 rows, N) -> (N, B, 3 rows, 3 cols) -> (..., B, 3, 3)
        return pos, rot.permute(3, 0, 2, 1).reshape(batch_shape + (num_out, 3, 3))

    def _evaluate_into(
        self, flat: Tensor, want_rotations: bool, chunk: int
    ) -> tuple[Tensor, Tensor | None]:
        """Without autograd: ``(N, Q)`` -> positions ``(B, 3, N)``, rotations ``(B, 3 cols, 3 rows, N)``.

        Every kernel writes into preallocated memory: the outputs, or a small workspace reused by
        every chunk (and, within a chunk, by frames no longer needed), so the kernels run on
        cache-resident data instead of streaming fresh allocations through memory.
        """
        schedule = self._schedules[want_rotations]
        n = flat.shape[0]
        num_out = len(self._output_index)
        out_pos = flat.new_empty(num_out, 3, n)  # (B, 3, N)
        out_rot = (
            flat.new_empty(num_out, 3, 3, n) if want_rotations else None
        )  # (B, 3 cols, 3 rows, N)
        num_joints = len(self._joint_cols)
        qpos_ws = flat.new_empty(self.qpos_dim, chunk)  # (Q, C): the chunk, batch last
        frames_ws = flat.new_empty(
            schedule.num_slots, 3, 3, chunk
        )  # (slots, 3 cols, 3 rows, C)
        trig_ws = flat.new_empty(2, num_joints, chunk)  # (cos/sin, J, C)
        quat_ws = flat.new_empty(4, chunk)  # (4, C): normalized root quaternion
        norm_ws = flat.new_empty(chunk)  # (C,)
        products_ws = flat.new_empty(
            4, 4, chunk
        )  # (4, 4, C): quaternion component products
        pairs_ws = flat.new_empty(
            2, 9, chunk
        )  # (2, 9 entries, C): the products each root entry combines
        unlisted = [i for i in range(len(self._plans)) if i not in self._output_slot]
        pos_ws = flat.new_empty(
            len(unlisted), 3, chunk
        )  # (tree bodies not in the output, 3, C)
        unlisted_row = {body: row for row, body in enumerate(unlisted)}
        joint_cols = (
            None if self._joint_slice is not None else self._joint_cols.to(flat.device)
        )
        root_tables = self._root_tables(flat)
        # NumPy's transposing copy is ~1.5x faster than torch's on CPU (measured, float32 and float64).
        numpy_transpose = flat.device.type == "cpu" and flat.dtype in (
            torch.float32,
            torch.float64,
        )
        if numpy_transpose:
            flat = flat.detach().resolve_neg()

        for lo in range(0, n, chunk):
            hi = min(lo + chunk, n)
            width = hi - lo
            qpos_t = qpos_ws[:, :width]
            if numpy_transpose:
                np.copyto(qpos_t.numpy(), flat[lo:hi].numpy().T)  # (N, Q) -> (Q, C)
            else:
                qpos_t.copy_(flat[lo:hi].transpose(0, 1))  # (N, Q) -> (Q, C)
            cos_t, sin_t = trig_ws[0, :, :width], trig_ws[1, :, :width]
            if joint_cols is None:
                theta = qpos_t[self._joint_slice]  # (J, C), a view of our own copy
            else:
                theta = torch.index_select(qpos_t, 0, joint_cols)
            for row, value in self._angle_offsets:  # frame turns (see the class notes)
                theta[row].add_(value)
            torch.cos(theta, out=cos_t)
            torch.sin(theta, out=sin_t)
            cos_rows, sin_rows = cos_t.unbind(0), sin_t.unbind(0)
            frames = frames_ws[..., :width]
            cols = [
                slot.unbind(0) for slot in frames.unbind(0)
            ]  # [slot][col] -> (3 rows, C)
            self._root_frame_into(
                qpos_t[3:7],
                frames[0].view(9, width) if width == chunk else None,
                frames[0],
                quat_ws[:, :width],
                norm_ws[:width],
                products_ws[..., :width],
                pairs_ws[..., :width],
                root_tables,
            )
            root_pos = qpos_t[:3]  # (3, C)
            chunk_pos = out_pos[..., lo:hi].unbind(0)  # B x (3, C)
            chunk_rot = out_rot[..., lo:hi].unbind(0) if out_rot is not None else None
            positions: list[Tensor] = []
            scratch = cols[schedule.scratch] if schedule.scratch >= 0 else None
            for i, (plan, step) in enumerate(zip(self._plans, schedule.steps)):
                p_cols = [cols[s][c] for s, c in step.parent_refs]
                p_pos = root_pos if plan.parent < 0 else positions[plan.parent]
                slot = self._output_slot.get(i)
                pos = (
                    chunk_pos[slot]
                    if slot is not None
                    else pos_ws[unlisted_row[i], :, :width]
                )
                # Position at θ = 0: parent position plus the constant offset in the parent's joint frame.
                if plan.offset_terms:
                    k0, w0 = plan.offset_terms[0]
                    torch.add(p_pos, p_cols[k0], alpha=w0, out=pos)
                    for k, w in plan.offset_terms[1:]:
                        pos.add_(p_cols[k], alpha=w)
                else:
                    pos.copy_(p_pos)
                positions.append(pos)
                anchored = plan.anchor_xy != (0.0, 0.0)
                own_cols = step.own_cols
                if plan.joint >= 0 and (own_cols[0] or own_cols[1] or anchored):
                    # M = F_parent · G: parent columns as they are, or weighted sums in the workspace.
                    m_cols = []
                    for k, terms in enumerate(plan.frame_terms[:2]):
                        if _is_unit(terms):
                            m_cols.append(p_cols[terms[0][0]])
                        else:
                            assert scratch is not None
                            m_cols.append(_combine_into(scratch[k], p_cols, terms))
                    m0, m1 = m_cols
                    c, s = cos_rows[plan.joint], sin_rows[plan.joint]
                    if anchored:
                        # A hinge anchored off the body origin also moves the body: x += M (a - Rz(θ) a).
                        ax, ay = plan.anchor_xy
                        omc = 1.0 - c
                        shift_x = omc * ax + s * (plan.flip * ay)
                        shift_y = omc * ay - s * (plan.flip * ax)
                        pos.addcmul_(m0, shift_x).addcmul_(m1, shift_y)
                    if own_cols[0] or own_cols[1]:
                        # F_b = M · Rz(±θ): mix the first two columns (those read later).
                        own = cols[step.own]
                        if own_cols[0]:
                            torch.mul(m0, c, out=own[0]).addcmul_(
                                m1, s, value=plan.flip
                            )
                        if own_cols[1]:
                            torch.mul(m1, c, out=own[1]).addcmul_(
                                m0, s, value=-plan.flip
                            )
                # The third column is M's (kept as the parent's column when unit).
                if own_cols[2]:
                    _combine_into(cols[step.own][2], p_cols, plan.frame_terms[2])
                if step.write_rotation:
                    assert (
                        chunk_rot is not None
                        and slot is not None
                        and step.frame_refs is not None
                    )
                    f_cols = [cols[s][c] for s, c in step.frame_refs]
                    # R_b = F_b Q_bᵀ: column c of R_b = Σ_j Q_b[c, j] F_b[:, j].
                    for rot_col, terms in zip(
                        chunk_rot[slot].unbind(0), plan.rotation_terms
                    ):
                        _combine_into(rot_col, f_cols, terms)
            for slot, i in enumerate(self._output_index):
                if i < 0:
                    chunk_pos[slot].copy_(root_pos)
                    if chunk_rot is not None:
                        chunk_rot[slot].copy_(frames[0])
                elif self._output_slot[i] != slot:  # a body listed twice
                    chunk_pos[slot].copy_(positions[i])
                    if chunk_rot is not None:
                        chunk_rot[slot].copy_(chunk_rot[self._output_slot[i]])
        return out_pos, out_rot

    def _root_tables(
        self, like: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Constant index/weight tensors of the root rotation on ``like``'s device and dtype (cached)."""
        key = (like.device, like.dtype)
        tables = self._root_table_cache.get(key)
        if tables is None:
            first = torch.tensor(_ROOT_FIRST, dtype=torch.long, device=like.device)
            second = torch.tensor(_ROOT_SECOND, dtype=torch.long, device=like.device)
            sign = torch.tensor(
                _ROOT_SIGN, dtype=like.dtype, device=like.device
            ).unsqueeze(1)  # (9, 1)
            scale = torch.tensor(
                _ROOT_SCALE, dtype=like.dtype, device=like.device
            ).unsqueeze(1)  # (9, 1)
            base = torch.tensor(
                _ROOT_BASE, dtype=like.dtype, device=like.device
            ).unsqueeze(1)  # (9, 1)
            tables = (first, second, sign, scale, base)
            self._root_table_cache[key] = tables
        return tables

    @staticmethod
    def _root_frame_into(
        quat: Tensor,
        out_flat: Tensor | None,
        out: Tensor,
        quat_ws: Tensor,
        norm_ws: Tensor,
        products_ws: Tensor,
        pairs_ws: Tensor,
        tables: tuple[Tensor, Tensor, Tensor, Tensor, Tensor],
    ) -> None:
        """Root rotation of wxyz quaternion rows ``(4, C)`` into ``out`` ``(3 cols, 3 rows, C)``.

        Same formula (and rounding) as :func:`_root_frame`: normalize, then ``1 - 2 (yy + zz)``
        and friends, with all nine entries in three kernels over gathered component products.
        """
        first, second, sign, scale, base = tables
        torch.mul(quat[0], quat[0], out=norm_ws)
        for k in range(1, 4):
            norm_ws.addcmul_(quat[k], quat[k])
        norm_ws.clamp_min_(1e-24).rsqrt_()  # normalize, as MuJoCo does
        torch.mul(quat, norm_ws, out=quat_ws)
        torch.mul(
            quat_ws.unsqueeze(1), quat_ws.unsqueeze(0), out=products_ws
        )  # (4, 4, C)
        products = (
            products_ws.view(16, -1)
            if products_ws.is_contiguous()
            else products_ws.reshape(16, -1)
        )
        torch.index_select(products, 0, first, out=pairs_ws[0])  # (9, C)
        torch.index_select(products, 0, second, out=pairs_ws[1])  # (9, C)
        pairs_ws[0].addcmul_(pairs_ws[1], sign)  # a ± b, exact
        if out_flat is not None:
            torch.addcmul(
                base, pairs_ws[0], scale, out=out_flat
            )  # base + scale · (a ± b), as 1 - 2 (a + b)
        else:
            out.copy_(
                (base + pairs_ws[0] * scale).view(3, 3, -1)
            )  # (9, C) -> (3 cols, 3 rows, C)

    def _evaluate(
        self, flat: Tensor, want_rotations: bool
    ) -> tuple[Tensor, Tensor | None]:
        """One chunk ``(N, Q)`` -> positions ``(B, 3, N)``, rotations ``(B, 3 cols, 3 rows, N)``.

        Internally frames are 3 column tensors of shape (3 rows, N) and positions (3, N).
        """
        qpos_t = flat.transpose(
            0, 1
        ).contiguous()  # (N, Q) -> (Q, N): batch last, rows contiguous
        if self._joint_slice is not None:
            theta = qpos_t[self._joint_slice]  # (J, N)
        else:
            theta = qpos_t.index_select(0, self._joint_cols.to(flat.device))
        if self._angle_offsets:
            theta = theta + torch.from_numpy(self._angle_offset_column).to(theta)
        sin_t = theta.sin()
        cos_rows = theta.cos().unbind(0)
        sin_rows = sin_t.unbind(0)
        neg_sin_rows = (-sin_t).unbind(0) if self._needs_negated else sin_rows
        root_cols = _root_frame(qpos_t[3:7])
        root_pos = qpos_t[:3]  # (3, N)

        frames: list[tuple[Tensor, ...] | None] = []
        kept: dict[
            int, tuple[Tensor, ...]
        ] = {}  # frames of outputs, when rotations are wanted
        positions: list[Tensor] = []
        # Without autograd, positions are computed in place into the output buffer (no final stack).
        direct = not (torch.is_grad_enabled() and flat.requires_grad)
        out_buffer = (
            flat.new_empty(len(self._output_index), 3, flat.shape[0])
            if direct
            else None
        )  # (B, 3, N)
        for i, plan in enumerate(self._plans):
            for done in self._release_after[i - 1] if i else ():
                frames[done] = None
            p_cols = root_cols if plan.parent < 0 else frames[plan.parent]
            p_pos = root_pos if plan.parent < 0 else positions[plan.parent]
            assert p_cols is not None
            # Position at θ = 0: parent position plus the constant offset in the parent's joint frame.
            slot = self._output_slot.get(i) if out_buffer is not None else None
            if slot is not None:
                pos = out_buffer[slot]
                if plan.offset_terms:
                    k0, w0 = plan.offset_terms[0]
                    torch.add(p_pos, p_cols[k0], alpha=w0, out=pos)
                else:
                    pos.copy_(p_pos)
                for k, w in plan.offset_terms[1:]:
                    pos.add_(p_cols[k], alpha=w)
            elif plan.offset_terms:
                (k0, w0), rest = plan.offset_terms[0], plan.offset_terms[1:]
                pos = torch.add(
                    p_pos, p_cols[k0], alpha=w0
                )  # fresh tensor: the rest accumulates in place
                for k, w in rest:
                    pos.add_(p_cols[k], alpha=w)
            else:
                pos = p_pos
            need_frame = self._has_child[i] or (
                want_rotations and i in self._output_set
            )
            if plan.joint < 0:
                frames.append(
                    p_cols if need_frame else None
                )  # welded: same joint frame as the parent
                if want_rotations and i in self._output_set:
                    kept[i] = p_cols
                positions.append(pos)
                continue
            ax, ay = plan.anchor_xy
            if not need_frame and ax == 0.0 and ay == 0.0:
                frames.append(None)
                positions.append(pos)
                continue
            m0, m1, m2 = (_combine(p_cols, t) for t in plan.frame_terms)
            c = cos_rows[plan.joint]
            s = sin_rows[plan.joint] if plan.flip > 0 else neg_sin_rows[plan.joint]
            if ax != 0.0 or ay != 0.0:
                # A hinge anchored off the body origin also moves the body: x += M (a - Rz(θ) a).
                omc = 1.0 - c
                shift_x, shift_y = omc * ax + s * ay, omc * ay - s * ax
                if slot is not None:
                    pos.addcmul_(m0, shift_x).addcmul_(m1, shift_y)
                else:
                    pos = torch.addcmul(pos, m0, shift_x).addcmul_(m1, shift_y)
            positions.append(pos)
            if need_frame:
                # F_b = M · Rz(θ): mix the first two columns, keep the third.
                # In place on the fresh products: mul saves its inputs, not its output, for backward.
                f0 = torch.mul(m0, c).addcmul_(m1, s)
                f1 = torch.mul(m1, c).addcmul_(m0, s, value=-1.0)
                frames.append((f0, f1, m2))
                if want_rotations and i in self._output_set:
                    kept[i] = (f0, f1, m2)
            else:
                frames.append(None)

        if out_buffer is not None:
            for slot, i in enumerate(self._output_index):
                if i < 0:
                    out_buffer[slot].copy_(root_pos)
                elif self._output_slot[i] != slot:  # a body listed twice
                    out_buffer[slot].copy_(positions[i])
            out_pos = out_buffer
        else:
            out_pos = torch.stack(
                [root_pos if i < 0 else positions[i] for i in self._output_index]
            )  # (B, 3, N)
        if not want_rotations:
            return out_pos, None
        out_rot = []
        for i in self._output_index:
            cols = (
                root_cols
                if i < 0
                else tuple(_combine(kept[i], t) for t in self._plans[i].rotation_terms)
            )
            out_rot.append(
                torch.stack(cols)
            )  # 3 cols x (3 rows, N) -> (3 cols, 3 rows, N)
        return out_pos, torch.stack(out_rot)  # (B, 3 cols, 3 rows, N)

    # ------------------------------------------------------------------ introspection
    @property
    def num_tree_bodies(self) -> int:
        """Bodies evaluated per call besides the root (outputs and their ancestors)."""
        return len(self._plans)

    def __repr__(self) -> str:
        return (
            f"ForwardKinematics(bodies={len(self.body_names)}, joints={len(self.joint_names)}, "
            f"tree_bodies={self.num_tree_bodies}, chunk_size={self.chunk_size})"
        )
