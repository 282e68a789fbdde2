"""Tests for omg_core.motion.rotations: quaternion (wxyz), matrix, 6D, axis-angle and heading algebra."""

from __future__ import annotations

import math

import pytest
import torch

from omg_core.motion import rotations as R

F64 = torch.float64


def random_quats(*shape: int, seed: int = 0, dtype: torch.dtype = F64) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return R.quat_normalize(torch.randn(*shape, 4, generator=gen, dtype=dtype))


def same_rotation(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Max |a - b| up to the q / -q ambiguity, per quaternion."""
    return torch.minimum((a - b).abs().amax(-1), (a + b).abs().amax(-1))


def rot_x(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=F64)


def rot_y(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=F64)


def rot_z(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=F64)


AXES = {name: torch.eye(3, dtype=F64)[i] for i, name in enumerate("xyz")}


# --------------------------------------------------------------------------- conventions


def test_quat_to_matrix_matches_elementary_rotations() -> None:
    for name, mat in (("x", rot_x), ("y", rot_y), ("z", rot_z)):
        for angle in (0.3, -1.2, 2.9):
            q = R.quat_from_axis_angle(AXES[name], torch.tensor(angle, dtype=F64))
            torch.testing.assert_close(R.quat_to_matrix(q), mat(angle), rtol=0, atol=1e-15)


def test_quaternion_is_wxyz_and_rotates_actively() -> None:
    quarter_turn_z = torch.tensor([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)], dtype=F64)
    x_axis = torch.tensor([1.0, 0, 0], dtype=F64)
    torch.testing.assert_close(R.quat_rotate(quarter_turn_z, x_axis), torch.tensor([0, 1.0, 0], dtype=F64))


# --------------------------------------------------------------------------- products and rotation


def test_quat_mul_matches_matrix_product() -> None:
    a, b = random_quats(64, seed=1), random_quats(64, seed=2)
    torch.testing.assert_close(R.quat_to_matrix(R.quat_mul(a, b)), R.quat_to_matrix(a) @ R.quat_to_matrix(b))


def test_quat_rotate_matches_matrix_vector_product() -> None:
    q = random_quats(64, seed=3)
    v = torch.randn(64, 3, generator=torch.Generator().manual_seed(4), dtype=F64)
    torch.testing.assert_close(R.quat_rotate(q, v), (R.quat_to_matrix(q) @ v[..., None])[..., 0])


def test_inverse_and_conjugate() -> None:
    q = random_quats(16, seed=5)
    identity = torch.tensor([1.0, 0, 0, 0], dtype=F64).expand(16, 4)
    torch.testing.assert_close(R.quat_mul(q, R.quat_conjugate(q)), identity)
    scaled = 3.0 * q  # non-unit: the inverse still composes to the identity
    torch.testing.assert_close(R.quat_mul(scaled, R.quat_inverse(scaled)), identity)
    torch.testing.assert_close(R.quat_normalize(scaled), q)


def test_broadcasting_of_products() -> None:
    a = random_quats(1, 4, seed=6)
    b = random_quats(5, 1, seed=7)
    assert R.quat_mul(a, b).shape == (5, 4, 4)
    v = torch.zeros(2, 5, 1, 3, dtype=F64)
    assert R.quat_rotate(b, v).shape == (2, 5, 1, 3)


# --------------------------------------------------------------------------- matrix <-> quaternion


def test_matrix_quat_round_trip_random() -> None:
    q = random_quats(500, seed=8)
    back = R.matrix_to_quat(R.quat_to_matrix(q))
    assert same_rotation(back, q).max() < 1e-14
    assert (back[..., 0] >= 0).all()
    torch.testing.assert_close(back.norm(dim=-1), torch.ones(500, dtype=F64))


@pytest.mark.parametrize(
    "axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, -1, 1], [1, -2, 3], [-0.3, 0.1, 0.95]]
)
@pytest.mark.parametrize("angle", [math.pi, math.pi - 1e-7, math.pi / 2, 1e-9, 0.0])
def test_matrix_quat_round_trip_special_angles(axis: list[float], angle: float) -> None:
    q = R.quat_from_axis_angle(torch.tensor(axis, dtype=F64), torch.tensor(angle, dtype=F64))
    mat = R.quat_to_matrix(q)
    back = R.matrix_to_quat(mat)
    assert same_rotation(back, q) < 1e-12
    torch.testing.assert_close(R.quat_to_matrix(back), mat, rtol=0, atol=1e-12)


def test_matrix_to_quat_of_orthogonal_matrices() -> None:
    gen = torch.Generator().manual_seed(9)
    q_factor, _ = torch.linalg.qr(torch.randn(100, 3, 3, generator=gen, dtype=F64))
    mats = q_factor * torch.linalg.det(q_factor)[:, None, None]  # make every one a proper rotation
    torch.testing.assert_close(R.quat_to_matrix(R.matrix_to_quat(mats)), mats)


def test_standardize_picks_nonnegative_w() -> None:
    q = random_quats(100, seed=10)
    out = R.quat_standardize(q)
    assert (out[..., 0] >= 0).all()
    assert same_rotation(out, q).max() == 0


# --------------------------------------------------------------------------- 6D representation


def test_rot6d_is_first_two_rows() -> None:
    mat = R.quat_to_matrix(random_quats(8, seed=11))
    d6 = R.matrix_to_rot6d(mat)
    torch.testing.assert_close(d6[..., :3], mat[..., 0, :])
    torch.testing.assert_close(d6[..., 3:], mat[..., 1, :])


def test_rot6d_round_trip() -> None:
    q = random_quats(200, seed=12)
    mat = R.quat_to_matrix(q)
    torch.testing.assert_close(R.rot6d_to_matrix(R.matrix_to_rot6d(mat)), mat, rtol=0, atol=1e-14)
    assert same_rotation(R.rot6d_to_quat(R.quat_to_rot6d(q)), q).max() < 1e-14


def test_rot6d_to_matrix_orthonormalizes_any_input() -> None:
    d6 = torch.randn(100, 6, generator=torch.Generator().manual_seed(13), dtype=F64)
    mat = R.rot6d_to_matrix(d6)
    eye = torch.eye(3, dtype=F64).expand(100, 3, 3)
    torch.testing.assert_close(mat.transpose(-1, -2) @ mat, eye)
    torch.testing.assert_close(torch.linalg.det(mat), torch.ones(100, dtype=F64))
    # Gram-Schmidt keeps the first row's direction, and the second row stays in the rows' plane.
    torch.testing.assert_close(mat[..., 0, :], d6[..., :3] / d6[..., :3].norm(dim=-1, keepdim=True))
    normal = torch.linalg.cross(d6[..., :3], d6[..., 3:])
    torch.testing.assert_close((mat[..., 1, :] * normal).sum(-1), torch.zeros(100, dtype=F64))


# --------------------------------------------------------------------------- axis-angle


def test_axis_angle_round_trip() -> None:
    gen = torch.Generator().manual_seed(14)
    axis = torch.nn.functional.normalize(torch.randn(200, 3, generator=gen, dtype=F64), dim=-1)
    angle = torch.rand(200, generator=gen, dtype=F64) * math.pi
    rotvec = R.quat_to_axis_angle(R.quat_from_axis_angle(axis, angle))
    torch.testing.assert_close(rotvec, axis * angle[:, None])


def test_axis_angle_small_and_half_turn() -> None:
    tiny = R.quat_from_axis_angle(AXES["y"], torch.tensor(1e-9, dtype=F64))
    torch.testing.assert_close(R.quat_to_axis_angle(tiny), torch.tensor([0, 1e-9, 0], dtype=F64), rtol=1e-6, atol=0)
    half = R.quat_from_axis_angle(AXES["z"], torch.tensor(math.pi, dtype=F64))
    torch.testing.assert_close(R.quat_to_axis_angle(half).norm(), torch.tensor(math.pi, dtype=F64))
    # q and -q give the same rotation vector (angle in [0, pi]).
    q = random_quats(10, seed=15)
    torch.testing.assert_close(R.quat_to_axis_angle(q), R.quat_to_axis_angle(-q))


# --------------------------------------------------------------------------- heading


def test_yaw_round_trip() -> None:
    yaw = torch.linspace(-math.pi + 1e-6, math.pi - 1e-6, 101, dtype=F64)
    torch.testing.assert_close(R.quat_yaw(R.quat_from_yaw(yaw)), yaw)


def test_heading_removes_pitch_and_roll() -> None:
    gen = torch.Generator().manual_seed(16)
    yaw = (torch.rand(300, generator=gen, dtype=F64) * 2 - 1) * math.pi
    pitch = (torch.rand(300, generator=gen, dtype=F64) * 2 - 1) * 1.4  # below 90°: heading is defined
    roll = (torch.rand(300, generator=gen, dtype=F64) * 2 - 1) * math.pi
    q = R.quat_mul(
        R.quat_mul(R.quat_from_yaw(yaw), R.quat_from_axis_angle(AXES["y"].expand(300, 3), pitch)),
        R.quat_from_axis_angle(AXES["x"].expand(300, 3), roll),
    )  # z-y-x Euler angles
    heading = R.quat_heading(q)
    assert heading[..., 1:3].abs().max() == 0  # a rotation about z only
    assert same_rotation(heading, R.quat_from_yaw(yaw)).max() < 1e-12
    local = R.quat_mul(R.quat_conjugate(heading), q)
    assert R.quat_yaw(local).abs().max() < 1e-12  # heading removed ...
    torch.testing.assert_close(R.quat_tilt_angle(local), R.quat_tilt_angle(q))  # ... tilt kept


def test_heading_of_tilt_only_rotation_is_identity() -> None:
    for axis in ("x", "y"):
        q = R.quat_from_axis_angle(AXES[axis], torch.tensor(0.7, dtype=F64))
        assert same_rotation(R.quat_heading(q), torch.tensor([1.0, 0, 0, 0], dtype=F64)) < 1e-15


def test_tilt_angle() -> None:
    torch.testing.assert_close(
        R.quat_tilt_angle(R.quat_from_axis_angle(AXES["x"], torch.tensor(0.3, dtype=F64))), torch.tensor(0.3, dtype=F64)
    )
    assert R.quat_tilt_angle(R.quat_from_yaw(torch.tensor(2.0, dtype=F64))) < 1e-7


# --------------------------------------------------------------------------- slerp


def test_slerp_endpoints_and_midpoint() -> None:
    q0, q1 = random_quats(32, seed=17), random_quats(32, seed=18)
    assert same_rotation(R.quat_slerp(q0, q1, 0.0), q0).max() < 1e-14
    assert same_rotation(R.quat_slerp(q0, q1, 1.0), q1).max() < 1e-14
    # The midpoint is the half-way rotation: relative rotation of half the angle about the same axis.
    mid = R.quat_slerp(q0, q1, 0.5)
    rel = R.quat_to_axis_angle(R.quat_mul(R.quat_conjugate(q0), q1))
    rel_mid = R.quat_to_axis_angle(R.quat_mul(R.quat_conjugate(q0), mid))
    torch.testing.assert_close(rel_mid, rel / 2)


def test_slerp_takes_shorter_arc_and_constant_speed() -> None:
    q0 = torch.tensor([1.0, 0, 0, 0], dtype=F64)
    q1 = R.quat_from_axis_angle(AXES["z"], torch.tensor(2.0, dtype=F64))
    assert same_rotation(R.quat_slerp(q0, -q1, 0.3), R.quat_slerp(q0, q1, 0.3)) < 1e-15
    t = torch.linspace(0, 1, 11, dtype=F64)
    angles = R.quat_yaw(R.quat_slerp(q0.expand(11, 4), q1.expand(11, 4), t))
    torch.testing.assert_close(angles, 2.0 * t)


def test_slerp_t_broadcasts_over_batch() -> None:
    q0, q1 = random_quats(seed=19), random_quats(seed=20)
    out = R.quat_slerp(q0, q1, torch.tensor([0.0, 0.25, 1.0], dtype=F64))  # unbatched pair, 3 times
    assert out.shape == (3, 4)
    assert same_rotation(out[0], q0) < 1e-14 and same_rotation(out[2], q1) < 1e-14
    assert R.quat_slerp(random_quats(4, 5), random_quats(4, 5), torch.rand(4, 5, dtype=F64)).shape == (4, 5, 4)


def test_slerp_of_identical_quaternions() -> None:
    q = random_quats(6, seed=21)
    torch.testing.assert_close(R.quat_slerp(q, q, 0.4), q)


# --------------------------------------------------------------------------- shapes, dtypes, gradients

UNARY = [
    (R.quat_normalize, 4, (4,)),
    (R.quat_conjugate, 4, (4,)),
    (R.quat_to_matrix, 4, (3, 3)),
    (R.quat_yaw, 4, ()),
    (R.quat_heading, 4, (4,)),
    (R.quat_tilt_angle, 4, ()),
    (R.quat_to_rot6d, 4, (6,)),
    (R.quat_to_axis_angle, 4, (3,)),
    (R.quat_standardize, 4, (4,)),
    (R.rot6d_to_matrix, 6, (3, 3)),
    (R.rot6d_to_quat, 6, (4,)),
]


@pytest.mark.parametrize("fn,in_dim,out_tail", UNARY, ids=[f.__name__ for f, _, _ in UNARY])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_batch_shapes_and_dtypes(fn, in_dim: int, out_tail: tuple[int, ...], dtype: torch.dtype) -> None:
    x = torch.randn(2, 3, 5, in_dim, generator=torch.Generator().manual_seed(22), dtype=dtype)
    if in_dim == 4:
        x = R.quat_normalize(x)
    out = fn(x)
    assert out.shape == (2, 3, 5) + out_tail
    assert out.dtype == dtype
    unbatched = fn(x[0, 0, 0])
    assert unbatched.shape == out_tail
    torch.testing.assert_close(unbatched, out[0, 0, 0])


def test_matrix_functions_batch_shapes() -> None:
    mats = R.quat_to_matrix(random_quats(2, 3))
    assert R.matrix_to_quat(mats).shape == (2, 3, 4)
    assert R.matrix_to_rot6d(mats).shape == (2, 3, 6)
    assert R.quat_from_axis_angle(torch.ones(2, 3, 3, dtype=F64), torch.ones(2, 3, dtype=F64)).shape == (2, 3, 4)
    assert R.quat_from_yaw(torch.zeros(2, 3, dtype=F64)).shape == (2, 3, 4)


def test_float32_accuracy() -> None:
    q = random_quats(200, seed=23, dtype=torch.float32)
    assert same_rotation(R.matrix_to_quat(R.quat_to_matrix(q)), q).max() < 1e-6
    assert same_rotation(R.rot6d_to_quat(R.quat_to_rot6d(q)), q).max() < 1e-6


def test_gradcheck_core_functions() -> None:
    q = random_quats(3, seed=24).requires_grad_(True)
    p = random_quats(3, seed=25).requires_grad_(True)
    v = torch.randn(3, 3, dtype=F64, requires_grad=True)
    d6 = torch.randn(3, 6, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(R.quat_mul, (q, p))
    assert torch.autograd.gradcheck(R.quat_rotate, (q, v))
    assert torch.autograd.gradcheck(lambda x: R.matrix_to_quat(R.quat_to_matrix(R.quat_normalize(x))), (q,))
    assert torch.autograd.gradcheck(R.rot6d_to_matrix, (d6,))
    assert torch.autograd.gradcheck(lambda a, b: R.quat_slerp(a, b, 0.3), (q, p))
    assert torch.autograd.gradcheck(R.quat_to_axis_angle, (q,))
    assert torch.autograd.gradcheck(R.quat_yaw, (q,))


@pytest.mark.parametrize(
    "case",
    ["identity_matrix", "half_turn_matrix", "identity_axis_angle", "identical_slerp", "half_turn_axis_angle"],
)
def test_gradients_finite_at_degenerate_points(case: str) -> None:
    if case == "identity_matrix":
        x = torch.eye(3, dtype=F64, requires_grad=True)
        out = R.matrix_to_quat(x)
    elif case == "half_turn_matrix":
        x = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=F64)).requires_grad_(True)
        out = R.matrix_to_quat(x)
    elif case == "identity_axis_angle":
        x = torch.tensor([1.0, 0, 0, 0], dtype=F64, requires_grad=True)
        out = R.quat_to_axis_angle(x)
    elif case == "half_turn_axis_angle":
        x = torch.tensor([0.0, 0, 0, 1], dtype=F64, requires_grad=True)
        out = R.quat_to_axis_angle(x)
    else:
        x = random_quats(4, seed=26).requires_grad_(True)
        out = R.quat_slerp(x, x.detach().clone(), 0.3) + R.quat_slerp(x, x, 0.7)
    (out * torch.arange(1, out.numel() + 1, dtype=F64).reshape(out.shape)).sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()
