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
- ``Q_b`` is chosen so that ``G_b`` is a permutation whenever the geometry
  allows it (always, for coordinate-axis joints without a fixed rotation
  between them), so ``M``'s columns are the parent's columns themselves, not
  copies. Constant matrices are applied as scalar-weighted sums that skip exact
  zeros. A body then costs four fused kernels for its rotation and at most
  three for its position, each over a contiguous ``(3, N)`` tensor.
- Tensors are component-major with the batch last, so every kernel streams
  over contiguous memory, and the per-kernel working set stays cache-sized.
  The Python loop runs over the tree's bodies (29 for the G1); each step is
  vectorized over the whole batch (chunked on CPU for very large batches).
- Leaf bodies' frames are skipped unless orientations are requested.

Works for any batch shape, float32/float64 and any device, and is
differentiable with respect to ``qpos``.
"""

from __future__ import annotations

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
    frame_terms: tuple[_Terms, _Terms, _Terms]  # M = F_parent · G as weighted sums of parent columns
    flip: float  # +1, or -1 when the frame's z axis is the negated hinge axis (angle sign flips)
    offset_terms: _Terms  # x_b - x_parent (at θ = 0) as a weighted sum of parent columns
    anchor_xy: tuple[float, float]  # hinge anchor (joint frame x, y); nonzero moves the body with θ
    rotation_terms: tuple[_Terms, _Terms, _Terms]  # R_b = F_b · Q_bᵀ as weighted sums of F_b's columns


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


def _is_signed_permutation(mat: np.ndarray) -> bool:
    nonzero = mat != 0.0
    return bool(
        np.all(np.isin(np.abs(mat[nonzero]), (1.0,))) and np.all(nonzero.sum(0) == 1) and np.all(nonzero.sum(1) == 1)
    )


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


def _root_frame(quat: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Rotation matrix columns, 3 x (3 rows, N), of root quaternions given as rows (4, N) wxyz."""
    w, x, y, z = quat.unbind(0)
    inv_norm = (w * w + x * x + y * y + z * z).clamp_min(1e-24).rsqrt()  # normalize, as MuJoCo does
    w, x, y, z = w * inv_norm, x * inv_norm, y * inv_norm, z * inv_norm
    xx, yy, zz, xy, xz, yz, wx, wy, wz = x * x, y * y, z * z, x * y, x * z, y * z, w * x, w * y, w * z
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
        if not (len(tree_joint) == num_tree == len(body_pos) == len(body_quat) == len(joint_axis) == len(joint_pos)):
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

        plans: list[_BodyPlan] = []
        joint_frames: list[np.ndarray] = []  # Q_b per tree body
        for i in range(num_tree):
            q_parent = np.eye(3) if parent[i] < 0 else joint_frames[parent[i]]
            rot_body = _quat_to_matrix_np(body_quat[i])
            offset = q_parent.T @ np.asarray(body_pos[i], dtype=np.float64)  # in the parent's joint frame
            flip = 1.0
            anchor_xy = (0.0, 0.0)
            joint = -1
            if tree_joint[i] < 0:
                # Welded: pick Q_b = R_bodyᵀ Q_parent so that F_b = F_parent (G = I, no work).
                q_body = rot_body.T @ q_parent
                frame_g = np.eye(3)
            else:
                joint = joint_row[int(tree_joint[i])]
                axis = np.asarray(joint_axis[i], dtype=np.float64)
                axis = axis / np.linalg.norm(axis)
                q_body = _axis_frame(axis)
                frame_g = q_parent.T @ rot_body @ q_body
                if _is_signed_permutation(frame_g):
                    # Make G's z column +1 (flip the axis and the angle: R(a, θ) = R(-a, -θ)),
                    # then, if both x and y columns are negative, turn the frame by 180° about z.
                    if frame_g[:, 2].sum() < 0:
                        q_body = q_body @ np.diag([1.0, -1.0, -1.0])
                        flip = -1.0
                        frame_g = q_parent.T @ rot_body @ q_body
                    if frame_g[:, 0].sum() < 0 and frame_g[:, 1].sum() < 0:
                        q_body = q_body @ np.diag([-1.0, -1.0, 1.0])
                        frame_g = q_parent.T @ rot_body @ q_body
                anchor = q_body.T @ np.asarray(joint_pos[i], dtype=np.float64)
                anchor_xy = (float(anchor[0]), float(anchor[1]))
            joint_frames.append(q_body)
            plans.append(
                _BodyPlan(
                    parent=parent[i],
                    joint=joint,
                    frame_terms=(_terms(frame_g[:, 0]), _terms(frame_g[:, 1]), _terms(frame_g[:, 2])),
                    flip=flip,
                    offset_terms=_terms(offset),
                    anchor_xy=anchor_xy,
                    # R_b = F_b Q_bᵀ: column c of R_b = Σ_j Q_b[c, j] F_b[:, j].
                    rotation_terms=(_terms(q_body[0]), _terms(q_body[1]), _terms(q_body[2])),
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
        self._output_slot = {body: slot for slot, body in enumerate(self._output_index)}  # first slot per body
        self._needs_negated = any(p.flip < 0 for p in plans)
        self._tree_names: tuple[str, ...] = ()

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
        body_ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) for name in body_names]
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
            names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in roots]
            raise RobotModelError(f"{where}: the bodies must hang from one floating root, found roots {names}")
        root = roots[0]
        root_name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, root)
        if model.body_jntnum[root] != 1 or model.jnt_type[model.body_jntadr[root]] != mujoco.mjtJoint.mjJNT_FREE:
            raise RobotModelError(f"{where}: root body {root_name!r} needs exactly one free joint")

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
                raise RobotModelError(f"{where}: body {bname!r} must have a single hinge joint (found {njnt} joint(s))")
            if jname not in joint_slot:
                raise RobotModelError(f"{where}: body {bname!r} has joint {jname!r}, not one of the expected joints")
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
        fk._tree_names = tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in tree)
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
            raise ValueError(f"qpos must have shape (..., {self.qpos_dim}), got {tuple(qpos.shape)}")
        batch_shape = qpos.shape[:-1]
        num_out = len(self.body_names)
        flat = qpos.reshape(-1, self.qpos_dim)  # (..., Q) -> (N, Q)
        n = flat.shape[0]
        chunk = self.chunk_size if flat.device.type == "cpu" else max(n, 1)
        parts = [self._evaluate(flat[lo : lo + chunk], want_rotations) for lo in range(0, n, chunk)]
        if not parts:
            empty = flat.new_zeros(num_out, 3, 0)
            parts = [(empty, flat.new_zeros(num_out, 3, 3, 0) if want_rotations else None)]
        # Results are component-major with the batch last; the batch-first outputs are views of them
        # (a transposing copy would cost as much as the FK itself).
        pos = parts[0][0] if len(parts) == 1 else torch.cat([p for p, _ in parts], dim=-1)  # (B, 3, N)
        pos = pos.permute(2, 0, 1).reshape(batch_shape + (num_out, 3))  # (B, 3, N) -> (N, B, 3) -> (..., B, 3)
        if not want_rotations:
            return pos, None
        rots = [r for _, r in parts if r is not None]
        rot = rots[0] if len(rots) == 1 else torch.cat(rots, dim=-1)  # (B, 3 cols, 3 rows, N)
        # (B, 3 cols, 3 rows, N) -> (N, B, 3 rows, 3 cols) -> (..., B, 3, 3)
        return pos, rot.permute(3, 0, 2, 1).reshape(batch_shape + (num_out, 3, 3))

    def _evaluate(self, flat: Tensor, want_rotations: bool) -> tuple[Tensor, Tensor | None]:
        """One chunk ``(N, Q)`` -> positions ``(B, 3, N)``, rotations ``(B, 3 cols, 3 rows, N)``.

        Internally frames are 3 column tensors of shape (3 rows, N) and positions (3, N).
        """
        qpos_t = flat.transpose(0, 1).contiguous()  # (N, Q) -> (Q, N): batch last, rows contiguous
        if self._joint_slice is not None:
            theta = qpos_t[self._joint_slice]  # (J, N)
        else:
            theta = qpos_t.index_select(0, self._joint_cols.to(flat.device))
        sin_t = theta.sin()
        cos_rows = theta.cos().unbind(0)
        sin_rows = sin_t.unbind(0)
        neg_sin_rows = (-sin_t).unbind(0) if self._needs_negated else sin_rows
        root_cols = _root_frame(qpos_t[3:7])
        root_pos = qpos_t[:3]  # (3, N)

        frames: list[tuple[Tensor, ...] | None] = []
        kept: dict[int, tuple[Tensor, ...]] = {}  # frames of outputs, when rotations are wanted
        positions: list[Tensor] = []
        # Without autograd, positions are computed in place into the output buffer (no final stack).
        direct = not (torch.is_grad_enabled() and flat.requires_grad)
        out_buffer = flat.new_empty(len(self._output_index), 3, flat.shape[0]) if direct else None  # (B, 3, N)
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
                pos = torch.add(p_pos, p_cols[k0], alpha=w0)  # fresh tensor: the rest accumulates in place
                for k, w in rest:
                    pos.add_(p_cols[k], alpha=w)
            else:
                pos = p_pos
            need_frame = self._has_child[i] or (want_rotations and i in self._output_set)
            if plan.joint < 0:
                frames.append(p_cols if need_frame else None)  # welded: same joint frame as the parent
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
            out_pos = torch.stack([root_pos if i < 0 else positions[i] for i in self._output_index])  # (B, 3, N)
        if not want_rotations:
            return out_pos, None
        out_rot = []
        for i in self._output_index:
            cols = root_cols if i < 0 else tuple(_combine(kept[i], t) for t in self._plans[i].rotation_terms)
            out_rot.append(torch.stack(cols))  # 3 cols x (3 rows, N) -> (3 cols, 3 rows, N)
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
