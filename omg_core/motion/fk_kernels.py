"""Evaluation kernels of :class:`~omg_core.motion.fk.ForwardKinematics` (torch, every call).

Two paths over the same plan (:mod:`omg_core.motion.fk_plan`): without autograd every kernel writes
into preallocated memory (:func:`evaluate_into`); with autograd the same steps run out of place
(:func:`evaluate`) so that backward sees every intermediate.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from omg_core.motion.fk_plan import _is_unit, _Terms

if TYPE_CHECKING:
    from omg_core.motion.fk import ForwardKinematics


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



def evaluate_into(
    fk: ForwardKinematics, flat: Tensor, want_rotations: bool, chunk: int
) -> tuple[Tensor, Tensor | None]:
    """Without autograd: ``(N, Q)`` -> positions ``(B, 3, N)``, rotations ``(B, 3 cols, 3 rows, N)``.

    Every kernel writes into preallocated memory: the outputs, or a small workspace reused by
    every chunk (and, within a chunk, by frames no longer needed), so the kernels run on
    cache-resident data instead of streaming fresh allocations through memory.
    """
    schedule = fk._schedules[want_rotations]
    n = flat.shape[0]
    num_out = len(fk._output_index)
    out_pos = flat.new_empty(num_out, 3, n)  # (B, 3, N)
    out_rot = (
        flat.new_empty(num_out, 3, 3, n) if want_rotations else None
    )  # (B, 3 cols, 3 rows, N)
    num_joints = len(fk._joint_cols)
    qpos_ws = flat.new_empty(fk.qpos_dim, chunk)  # (Q, C): the chunk, batch last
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
    unlisted = [i for i in range(len(fk._plans)) if i not in fk._output_slot]
    pos_ws = flat.new_empty(
        len(unlisted), 3, chunk
    )  # (tree bodies not in the output, 3, C)
    unlisted_row = {body: row for row, body in enumerate(unlisted)}
    joint_cols = (
        None if fk._joint_slice is not None else fk._joint_cols.to(flat.device)
    )
    root_tables = _root_tables(fk._root_table_cache, flat)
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
            theta = qpos_t[fk._joint_slice]  # (J, C), a view of our own copy
        else:
            theta = torch.index_select(qpos_t, 0, joint_cols)
        for row, value in fk._angle_offsets:  # frame turns (see the class notes)
            theta[row].add_(value)
        torch.cos(theta, out=cos_t)
        torch.sin(theta, out=sin_t)
        cos_rows, sin_rows = cos_t.unbind(0), sin_t.unbind(0)
        frames = frames_ws[..., :width]
        cols = [
            slot.unbind(0) for slot in frames.unbind(0)
        ]  # [slot][col] -> (3 rows, C)
        _root_frame_into(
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
        for i, (plan, step) in enumerate(zip(fk._plans, schedule.steps)):
            p_cols = [cols[s][c] for s, c in step.parent_refs]
            p_pos = root_pos if plan.parent < 0 else positions[plan.parent]
            slot = fk._output_slot.get(i)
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
        for slot, i in enumerate(fk._output_index):
            if i < 0:
                chunk_pos[slot].copy_(root_pos)
                if chunk_rot is not None:
                    chunk_rot[slot].copy_(frames[0])
            elif fk._output_slot[i] != slot:  # a body listed twice
                chunk_pos[slot].copy_(positions[i])
                if chunk_rot is not None:
                    chunk_rot[slot].copy_(chunk_rot[fk._output_slot[i]])
    return out_pos, out_rot

def _root_tables(
    cache: dict[tuple[torch.device, torch.dtype], tuple[Tensor, ...]], like: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Constant index/weight tensors of the root rotation on ``like``'s device and dtype (cached)."""
    key = (like.device, like.dtype)
    tables = cache.get(key)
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
        cache[key] = tables
    return tables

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

def evaluate(
    fk: ForwardKinematics, flat: Tensor, want_rotations: bool
) -> tuple[Tensor, Tensor | None]:
    """One chunk ``(N, Q)`` -> positions ``(B, 3, N)``, rotations ``(B, 3 cols, 3 rows, N)``.

    Internally frames are 3 column tensors of shape (3 rows, N) and positions (3, N).
    """
    qpos_t = flat.transpose(
        0, 1
    ).contiguous()  # (N, Q) -> (Q, N): batch last, rows contiguous
    if fk._joint_slice is not None:
        theta = qpos_t[fk._joint_slice]  # (J, N)
    else:
        theta = qpos_t.index_select(0, fk._joint_cols.to(flat.device))
    if fk._angle_offsets:
        theta = theta + torch.from_numpy(fk._angle_offset_column).to(theta)
    sin_t = theta.sin()
    cos_rows = theta.cos().unbind(0)
    sin_rows = sin_t.unbind(0)
    neg_sin_rows = (-sin_t).unbind(0) if fk._needs_negated else sin_rows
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
        flat.new_empty(len(fk._output_index), 3, flat.shape[0])
        if direct
        else None
    )  # (B, 3, N)
    for i, plan in enumerate(fk._plans):
        for done in fk._release_after[i - 1] if i else ():
            frames[done] = None
        p_cols = root_cols if plan.parent < 0 else frames[plan.parent]
        p_pos = root_pos if plan.parent < 0 else positions[plan.parent]
        assert p_cols is not None
        # Position at θ = 0: parent position plus the constant offset in the parent's joint frame.
        slot = fk._output_slot.get(i) if out_buffer is not None else None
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
        need_frame = fk._has_child[i] or (
            want_rotations and i in fk._output_set
        )
        if plan.joint < 0:
            frames.append(
                p_cols if need_frame else None
            )  # welded: same joint frame as the parent
            if want_rotations and i in fk._output_set:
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
            if want_rotations and i in fk._output_set:
                kept[i] = (f0, f1, m2)
        else:
            frames.append(None)

    if out_buffer is not None:
        for slot, i in enumerate(fk._output_index):
            if i < 0:
                out_buffer[slot].copy_(root_pos)
            elif fk._output_slot[i] != slot:  # a body listed twice
                out_buffer[slot].copy_(positions[i])
        out_pos = out_buffer
    else:
        out_pos = torch.stack(
            [root_pos if i < 0 else positions[i] for i in fk._output_index]
        )  # (B, 3, N)
    if not want_rotations:
        return out_pos, None
    out_rot = []
    for i in fk._output_index:
        cols = (
            root_cols
            if i < 0
            else tuple(_combine(kept[i], t) for t in fk._plans[i].rotation_terms)
        )
        out_rot.append(
            torch.stack(cols)
        )  # 3 cols x (3 rows, N) -> (3 cols, 3 rows, N)
    return out_pos, torch.stack(out_rot)  # (B, 3 cols, 3 rows, N)
