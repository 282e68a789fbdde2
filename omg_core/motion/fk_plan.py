"""Construction-time plan of :class:`~omg_core.motion.fk.ForwardKinematics` (NumPy, once per model).

Per tree body: the constant joint frame ``Q_b`` (chosen to make ``G_b`` sparse), the weighted column
sums that replace constant matrix products, and the workspace schedule of the no-autograd path.
:mod:`omg_core.motion.fk` explains the method; :mod:`omg_core.motion.fk_kernels` runs the plan.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

# A weighted sum of parent columns: ((column index, weight), ...).
_Terms = tuple[tuple[int, float], ...]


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



def build_body_plans(
    *,
    parent: Sequence[int],
    has_child: Sequence[bool],
    tree_joint: Sequence[int],
    joint_row: dict[int, int],
    body_pos: np.ndarray,
    body_quat: np.ndarray,
    joint_axis: np.ndarray,
    joint_pos: np.ndarray,
) -> tuple[_BodyPlan, ...]:
    """One :class:`_BodyPlan` per tree body (parents first; arguments as in ``ForwardKinematics``)."""
    num_tree = len(parent)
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
    return tuple(plans)


def build_schedule(
    plans: Sequence[_BodyPlan],
    output_set: frozenset[int],
    has_child: Sequence[bool],
    release_after: Sequence[Sequence[int]],
    want_rotations: bool,
) -> _Schedule:
    """Assign workspace slots to frames for the no-autograd path (a dry run of the evaluation order).

    A slot holds one frame's three (3, N) columns. A frame column that equals a parent column
    (unit-weight permutation terms) refers to the parent's slot instead of being copied, so a slot
    is recycled only when no live frame refers to it any more. Recycling keeps the workspace a
    few frames large, hence cache-resident.
    """
    num_tree = len(plans)
    refcount: dict[int, int] = {
        0: 1 << 30
    }  # slot 0: the root frame, alive throughout
    free: list[int] = []
    num_slots = 1
    # A scratch slot for generic (non-permutation) M columns, consumed within one body's step.
    needs_scratch = any(
        not _is_unit(t)
        for p in plans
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

    needed = needed_columns(plans, output_set, want_rotations)
    for i, plan in enumerate(plans):
        parent_refs = root_refs if plan.parent < 0 else refs[plan.parent]
        assert parent_refs is not None
        is_output = i in output_set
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
        for done in release_after[i]:
            done_refs = refs[done]
            if done_refs is not None:
                release(done_refs)
            refs[done] = None
        if frame_refs is not None and not has_child[i]:
            # A leaf's frame only feeds its rotation output, written in this step.
            release(frame_refs)
            refs[i] = None
    return _Schedule(steps=tuple(steps), num_slots=num_slots, scratch=scratch)

def needed_columns(
    plans: Sequence[_BodyPlan], output_set: frozenset[int], want_rotations: bool
) -> list[set[int]]:
    """Per tree body: the columns of its frame that anything reads (children, rotation outputs).

    A frame column that nothing reads is not computed: a chain's last frame often feeds only
    its leaf child's offset, which may need a single column.
    """
    needed: list[set[int]] = [set() for _ in plans]
    for i in reversed(range(len(plans))):
        plan = plans[i]
        if want_rotations and i in output_set:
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
