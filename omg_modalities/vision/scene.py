"""The perceptive-locomotion scene: the G1 MJCF plus three coloured floor squares and a torso camera.

Following the paper's setup (app/ext_exp "Perceptive Locomotion"), three adjacent
squares — yellow, blue, red — lie on the floor in front of the robot; a camera rigidly
fixed to ``torso_link`` looks forward and down, so it sees the squares (and the robot's
own hands) the way a head-mounted RGB camera would. The robot file is never copied or
edited on disk: it is loaded as a :class:`mujoco.MjSpec`, the squares and the camera are
added to that spec, and the spec is compiled.

World frame: z up, the robot starts at the origin facing +x; squares are laid out
along y, from the robot's left (+y) to its right (-y).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from omg_core.errors import ConfigError, MotionFormatError
from omg_core.motion.qpos import QPOS_DIM, unit_root_qpos

if TYPE_CHECKING:
    import mujoco

__all__ = [
    "CAMERA_NAME",
    "QPOS_DIM",
    "TARGET_COLORS",
    "TargetSquare",
    "VisionScene",
    "VisionSceneConfig",
    "build_vision_scene",
    "sample_targets",
]

CAMERA_NAME = "omg_egocentric"
TARGET_GEOM_PREFIX = "omg_target_"
FLOOR_GEOM_NAME = "omg_vision_floor"
# Saturated, well-separated hues, so each square stays identifiable under any lighting.
TARGET_COLORS: dict[str, tuple[float, float, float]] = {
    "yellow": (0.95, 0.80, 0.05),
    "blue": (0.10, 0.25, 0.95),
    "red": (0.90, 0.10, 0.10),
}
_SQUARE_HALF_THICKNESS_M = 0.001  # thin enough to walk over, thick enough not to z-fight the floor


def _ordered_range(name: str, value: tuple[float, float]) -> tuple[float, float]:
    low, high = value
    if not (math.isfinite(low) and math.isfinite(high) and low <= high):
        raise ValueError(f"{name}: expected finite (low, high) with low <= high, got {value}")
    return value


class VisionSceneConfig(BaseModel):
    """Where the squares go (ranges sampled per seed) and how the egocentric camera is mounted."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    colors: tuple[str, ...] = Field(
        ("yellow", "blue", "red"), min_length=1, description="Target squares, by TARGET_COLORS name."
    )
    square_size_m: float = Field(0.5, gt=0.0, le=5.0, description="Side of each square (m).")
    gap_m: float = Field(0.0, ge=0.0, le=5.0, description="Space between neighbouring squares (0: adjacent).")
    distance_m: tuple[float, float] = Field(
        (1.5, 2.5), description="Range of the forward (+x) distance from the origin to the squares' centre line (m)."
    )
    lateral_offset_m: tuple[float, float] = Field(
        (-0.3, 0.3), description="Range of the sideways (y) shift of the row's centre (m)."
    )
    shuffle_colors: bool = Field(True, description="Permute the left-to-right colour order per seed.")
    neutral_floor: bool = Field(
        True,
        description="Replace the robot file's floor by a grey checker floor, so images do not depend on the MJCF.",
    )
    camera_body: str = Field("torso_link", description="Body the camera is rigidly attached to.")
    camera_pos_m: tuple[float, float, float] = Field(
        (0.085, 0.0, 0.40), description="Camera position in the camera body's frame (m): just in front of the G1 head."
    )
    camera_pitch_deg: float = Field(
        35.0, ge=0.0, le=90.0, description="Downward tilt of the optical axis from the body's +x (deg)."
    )
    camera_fovy_deg: float = Field(60.0, gt=1.0, lt=179.0, description="Vertical field of view (deg).")
    image_size: int = Field(64, ge=8, le=1024, description="Side of the square image rendered (px).")

    @field_validator("colors")
    @classmethod
    def _known_colors(cls, colors: tuple[str, ...]) -> tuple[str, ...]:
        unknown = [color for color in colors if color not in TARGET_COLORS]
        if unknown:
            raise ValueError(f"unknown target colours {unknown}; known: {sorted(TARGET_COLORS)}")
        if len(set(colors)) != len(colors):
            raise ValueError(f"target colours must be unique, got {list(colors)}")
        return colors

    @model_validator(mode="after")
    def _ranges(self) -> VisionSceneConfig:
        _ordered_range("distance_m", self.distance_m)
        _ordered_range("lateral_offset_m", self.lateral_offset_m)
        if self.distance_m[0] <= 0.0:
            raise ValueError(f"distance_m: the squares must lie in front of the robot (> 0 m), got {self.distance_m}")
        return self


@dataclass(frozen=True)
class TargetSquare:
    """One coloured square on the floor: its colour name, RGB, centre (x, y) in metres and side length."""

    name: str
    rgb: tuple[float, float, float]
    center: tuple[float, float]
    size: float

    def contains(self, xy: Any) -> np.ndarray | bool:
        """Whether horizontal position(s) ``xy`` (..., 2) lie inside the square (the paper's success test)."""
        points = np.asarray(xy, dtype=np.float64)
        if points.shape[-1:] != (2,):
            raise ConfigError(f"TargetSquare.contains: expected positions (..., 2), got shape {points.shape}")
        half = self.size / 2.0
        inside = (np.abs(points[..., 0] - self.center[0]) <= half) & (np.abs(points[..., 1] - self.center[1]) <= half)
        return bool(inside) if inside.ndim == 0 else inside


def sample_targets(config: VisionSceneConfig | None = None, seed: int | None = None) -> tuple[TargetSquare, ...]:
    """The squares of one episode, left (+y) to right (-y).

    ``seed=None`` gives the canonical layout: colours in ``config.colors`` order, the row
    at the middle of both ranges. An int seed draws the distance, the sideways offset and
    (with ``shuffle_colors``) the colour order, reproducibly.
    """
    config = config or VisionSceneConfig()
    colors = list(config.colors)
    if seed is None:
        distance = sum(config.distance_m) / 2.0
        offset = sum(config.lateral_offset_m) / 2.0
    else:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ConfigError(f"vision scene seed: expected a non-negative int or None, got {seed!r}")
        rng = np.random.default_rng(int(seed))
        distance = float(rng.uniform(*config.distance_m))
        offset = float(rng.uniform(*config.lateral_offset_m))
        if config.shuffle_colors:
            colors = [colors[index] for index in rng.permutation(len(colors))]
    pitch = config.square_size_m + config.gap_m
    leftmost = offset + pitch * (len(colors) - 1) / 2.0
    return tuple(
        TargetSquare(
            name=color,
            rgb=TARGET_COLORS[color],
            center=(distance, leftmost - index * pitch),
            size=config.square_size_m,
        )
        for index, color in enumerate(colors)
    )


@dataclass(eq=False)
class VisionScene:
    """A compiled scene: the model, the targets in it, the camera, and the qpos36 -> MjData index map.

    Rendering needs an OpenGL context, created on first use by :meth:`renderer` and kept
    until :meth:`close` (or the end of a ``with`` block).
    """

    model: mujoco.MjModel
    config: VisionSceneConfig
    targets: tuple[TargetSquare, ...]
    camera_id: int
    root_qpos_adr: int
    joint_qpos_adr: np.ndarray
    mjcf_path: Path
    seed: int | None
    # The scene's EgocentricRenderer, opened by omg_modalities.vision.camera on the first render (the camera
    # module builds on this one, never the other way round); close() frees it.
    _renderer: Any = field(default=None, init=False, repr=False)

    @property
    def image_size(self) -> int:
        return self.config.image_size

    def target(self, name: str) -> TargetSquare:
        """The square of colour ``name``."""
        for square in self.targets:
            if square.name == name:
                return square
        raise ConfigError(f"vision scene: no {name!r} target; the scene has {[square.name for square in self.targets]}")

    def write_qpos(self, data: mujoco.MjData, qpos36: np.ndarray) -> None:
        """Put a (36,) qpos36 pose (root xyz, root quat wxyz, 29 joints in G1 order) into ``data``."""
        data.qpos[self.root_qpos_adr : self.root_qpos_adr + 7] = qpos36[:7]
        data.qpos[self.joint_qpos_adr] = qpos36[7:]

    def close(self) -> None:
        """Free the renderer's OpenGL resources (the scene stays usable; a later render opens a new context)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> VisionScene:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def _robot(robot: Any) -> Any:
    """A loaded ``G1`` from a G1, an MJCF path, or None (the shipped model / ``$OMG_G1_MJCF``)."""
    from omg_core.motion.g1 import G1

    if robot is None or isinstance(robot, (str, os.PathLike)):
        return G1.load(robot)
    if not isinstance(robot, G1):
        raise ConfigError(f"vision scene: robot must be a G1, an MJCF path or None, got {type(robot).__name__}")
    return robot


def _camera_quat(pitch_deg: float) -> np.ndarray:
    """Body-frame orientation (wxyz) of a camera looking along the body's +x, tilted down by ``pitch_deg``.

    MuJoCo cameras look along their -z with +y up: image right is the body's -y, and
    up is the forward axis tilted up by the pitch.
    """
    import mujoco

    pitch = math.radians(pitch_deg)
    right = np.array([0.0, -1.0, 0.0])
    up = np.array([math.sin(pitch), 0.0, math.cos(pitch)])
    backward = np.cross(right, up)  # camera +z, opposite the viewing direction
    rotation = np.stack([right, up, backward], axis=1)  # columns: camera axes in the body frame
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rotation.reshape(-1))  # [3,3] -> [9], row-major
    return quat


def _add_neutral_floor(spec: mujoco.MjSpec) -> None:
    import mujoco

    for geom in list(spec.worldbody.geoms):
        if geom.type == mujoco.mjtGeom.mjGEOM_PLANE:
            spec.delete(geom)
    texture = spec.add_texture()
    texture.name = "omg_vision_floor"
    texture.type = mujoco.mjtTexture.mjTEXTURE_2D
    texture.builtin = mujoco.mjtBuiltin.mjBUILTIN_CHECKER
    texture.rgb1 = [0.62, 0.62, 0.60]
    texture.rgb2 = [0.48, 0.48, 0.47]
    texture.width = 256
    texture.height = 256
    material = spec.add_material()
    material.name = "omg_vision_floor"
    textures = [""] * int(mujoco.mjtTextureRole.mjNTEXROLE)
    textures[int(mujoco.mjtTextureRole.mjTEXROLE_RGB)] = "omg_vision_floor"
    material.textures = textures
    material.texrepeat = [1.0, 1.0]  # with texuniform: one 1 m texture tile, i.e. 0.5 m checker cells
    material.texuniform = True
    material.reflectance = 0.0
    floor = spec.worldbody.add_geom()
    floor.name = FLOOR_GEOM_NAME
    floor.type = mujoco.mjtGeom.mjGEOM_PLANE
    floor.size = [0.0, 0.0, 0.05]  # infinite plane
    floor.material = "omg_vision_floor"
    floor.contype = 1
    floor.conaffinity = 1
    floor.condim = 3


def _has_floor(spec: mujoco.MjSpec) -> bool:
    import mujoco

    return any(geom.type == mujoco.mjtGeom.mjGEOM_PLANE for geom in spec.worldbody.geoms)


def _hide_duplicate_collision_geoms(model: mujoco.MjModel) -> None:
    """Make robot collision geoms invisible on bodies that also have visual-only geoms.

    Mesh G1 files draw every link twice (visual + collision copy); the camera sees the
    same robot with half the triangles. Alpha 0 makes MuJoCo skip the geom when
    drawing; kinematics is untouched.
    """
    robot = model.geom_bodyid != 0
    visual_only = robot & (model.geom_contype == 0) & (model.geom_conaffinity == 0)
    bodies_with_visuals = np.unique(model.geom_bodyid[visual_only])
    collision = robot & ~visual_only & np.isin(model.geom_bodyid, bodies_with_visuals)
    model.geom_rgba[collision, 3] = 0.0


def build_vision_scene(
    robot: Any = None,
    *,
    seed: int | None = None,
    config: VisionSceneConfig | None = None,
    targets: tuple[TargetSquare, ...] | None = None,
) -> VisionScene:
    """Compile the robot's MJCF with the target squares and the egocentric camera.

    robot: an ``omg_core.motion.g1.G1``, the path of a G1 MJCF (opened with ``G1.load``),
        or None for ``G1.load()`` (the shipped model, or ``$OMG_G1_MJCF``).
    seed: layout draw (see :func:`sample_targets`); None gives the canonical layout.
    targets: explicit squares instead of a draw.
    """
    import mujoco

    config = config or VisionSceneConfig()
    g1 = _robot(robot)  # validates the file is a G1 (joint tree, names) and gives the qpos36 joint order
    path = Path(g1.mjcf_path)
    try:
        spec = mujoco.MjSpec.from_file(str(path))
    except Exception as exc:  # mujoco raises ValueError with the parser's message
        raise ConfigError(f"vision scene: {path}: cannot parse MJCF: {exc}") from exc

    body = spec.body(config.camera_body)
    if body is None:
        raise ConfigError(f"vision scene: {path}: no body {config.camera_body!r} to mount the camera on")
    camera = body.add_camera()
    camera.name = CAMERA_NAME
    camera.pos = list(config.camera_pos_m)
    camera.quat = _camera_quat(config.camera_pitch_deg)
    camera.fovy = config.camera_fovy_deg

    if config.neutral_floor or not _has_floor(spec):
        _add_neutral_floor(spec)
    if len(spec.lights) == 0:
        light = spec.worldbody.add_light()
        light.name = "omg_vision_light"
        light.pos = [0.0, 0.0, 5.0]
        light.dir = [0.0, 0.0, -1.0]
        light.diffuse = [0.6, 0.6, 0.6]
        light.castshadow = False

    squares = sample_targets(config, seed) if targets is None else tuple(targets)
    if not squares:
        raise ConfigError("vision scene: needs at least one target square")
    for square in squares:
        geom = spec.worldbody.add_geom()
        geom.name = f"{TARGET_GEOM_PREFIX}{square.name}"
        geom.type = mujoco.mjtGeom.mjGEOM_BOX
        geom.size = [square.size / 2.0, square.size / 2.0, _SQUARE_HALF_THICKNESS_M]
        geom.pos = [square.center[0], square.center[1], _SQUARE_HALF_THICKNESS_M]
        geom.rgba = [*square.rgb, 1.0]
        geom.contype = 0  # a floor marking: seen, never touched
        geom.conaffinity = 0

    try:
        model = spec.compile()
    except Exception as exc:
        raise ConfigError(f"vision scene: {path}: cannot compile with the camera and targets: {exc}") from exc
    model.vis.quality.offsamples = 0  # no MSAA: a 64 px image gains nothing from it, software GL loses a lot
    _hide_duplicate_collision_geoms(model)

    root_qpos_adr, joint_qpos_adr = _qpos_map(model, path, list(g1.joint_names))
    return VisionScene(
        model=model,
        config=config,
        targets=squares,
        camera_id=int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA_NAME)),
        root_qpos_adr=root_qpos_adr,
        joint_qpos_adr=joint_qpos_adr,
        mjcf_path=path,
        seed=seed,
    )


def _qpos_map(model: mujoco.MjModel, path: Path, joint_names: list[str]) -> tuple[int, np.ndarray]:
    """Address of the free joint in MjData.qpos and of the 29 qpos36 joints, in qpos36 order."""
    import mujoco

    free = np.flatnonzero(model.jnt_type == int(mujoco.mjtJoint.mjJNT_FREE))
    if free.size != 1:
        raise ConfigError(f"vision scene: {path}: expected exactly one free (floating-base) joint, found {free.size}")
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name) for name in joint_names]
    missing = [name for name, index in zip(joint_names, ids) if index < 0]
    if missing:
        raise ConfigError(f"vision scene: {path}: joints {missing} (qpos36 order) not found in the MJCF")
    return int(model.jnt_qposadr[free[0]]), model.jnt_qposadr[np.asarray(ids)].astype(np.int64)


def validate_qpos(qpos: Any, *, what: str = "qpos") -> np.ndarray:
    """``qpos`` as float64 (36,) or (T, 36) with unit root quaternions.

    Raises MotionFormatError naming the frame and column of the first bad value.
    """
    array = np.asarray(qpos, dtype=np.float64)
    if array.ndim not in (1, 2) or array.shape[-1] != QPOS_DIM:
        raise MotionFormatError(f"{what}: expected qpos36 of shape ({QPOS_DIM},) or (T, {QPOS_DIM}), got {array.shape}")
    frames = unit_root_qpos(array.reshape(-1, QPOS_DIM), what)  # (36,) or (T,36) -> (T,36)
    return frames.reshape(array.shape)
