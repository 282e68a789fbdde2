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

This module is the front (:class:`ForwardKinematics`, built from an ``MjModel``); the construction-time
plan lives in :mod:`omg_core.motion.fk_plan`, the evaluation kernels in :mod:`omg_core.motion.fk_kernels`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import mujoco
import numpy as np
import torch
from torch import Tensor

from omg_core.errors import ConfigError
from omg_core.motion.fk_kernels import evaluate, evaluate_into
from omg_core.motion.fk_plan import build_body_plans, build_schedule
from omg_core.motion.rotations import matrix_to_quat

__all__ = ["ForwardKinematics", "RobotModelError"]

# Frames per chunk on CPU (measured best on 2 Sapphire Rapids cores). Each kernel touches a few (3, chunk)
# tensors (~200 KB in float64), which stay cache-resident; larger batches are split into chunks.
DEFAULT_CPU_CHUNK = 16384


class RobotModelError(ConfigError):
    """A robot description (MJCF) cannot be used: it does not compile or lacks the expected tree."""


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

        self._plans = build_body_plans(
            parent=parent,
            has_child=has_child,
            tree_joint=tree_joint,
            joint_row=joint_row,
            body_pos=body_pos,
            body_quat=body_quat,
            joint_axis=joint_axis,
            joint_pos=joint_pos,
        )
        plans = self._plans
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
            build_schedule(
                self._plans, self._output_set, self._has_child, self._release_after, False
            ),
            build_schedule(
                self._plans, self._output_set, self._has_child, self._release_after, True
            ),
        )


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

        tree_set, root = _floating_tree(model, body_ids, where)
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
            pos_bcn, rot_bccn = evaluate_into(
                self, flat, want_rotations, min(chunk, max(n, 1))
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
            evaluate(self, flat[lo : lo + chunk], want_rotations)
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


def _floating_tree(model: mujoco.MjModel, body_ids: Sequence[int], where: str) -> tuple[set[int], int]:
    """(the bodies on the way to ``body_ids`` below the world, their one floating root) of a compiled model."""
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

    return tree_set, root
