"""``mempose-synth``: table-top scenes of the six NOCS categories, rendered on the CPU, NOCS layout.

Pipeline, per scene (one arrangement, several views like a REAL275 sequence):

1. :func:`compose_scene` draws 3-6 objects of distinct random categories from the split's instance
   pool (:mod:`mempose.data.shapes`), gives each a metric size in a realistic range, stands it on
   the table with a random yaw (mugs and cameras are sometimes tilted a little) on a footprint that
   overlaps no other, and draws the appearance: part colours, a procedural texture, the table's
   texture, one directional light plus ambient.
2. :func:`sample_view` puts a camera 0.4-1.2 m from the objects, looking down at 20-60 deg; the views
   of one scene sweep round the arrangement.
3. :class:`SceneRenderer` casts one ray per pixel with open3d's ``RaycastingScene``. Depth is the
   camera-frame z of the hit (the rays are built with camera-frame direction ``((u - cx) / fx,
   (v - cy) / fy, 1)``, so ``t_hit`` *is* z); instance ids come from ``geometry_ids``; NOCS
   coordinates are the barycentric interpolation (weights ``1 - u - v, u, v``) of the hit
   triangle's canonical vertices; colour is Lambertian + Blinn-Phong shading with cast shadows
   (one occlusion ray per pixel toward the light). Sensor effects: Gaussian depth noise growing with
   depth, dropouts at depth edges and grazing angles, small hole blobs, zero depth on misses,
   image noise and blur. ``noise=False`` turns every random corruption off.
4. :func:`write_frame` writes the files of ``docs/data_formats.md``.

Frames (all OpenCV): camera x right, y down, z forward, metres. World: y up, the table top is the
plane y = 0. Object pose: ``p_cam = scale * R @ p_nocs + t`` (column vectors), ``scale`` = metric
diagonal of the NOCS box, so the metric box extents are ``scale * sizes``. Pixel (u = column,
v = row) back-projects as ``x = (u - cx) z / fx``, ``y = (v - cy) z / fy``, without a half-pixel
offset (the NOCS convention), and the rays are cast through exactly those points.

Everything is a pure function of ``(seed, split, scene index)``: the same command writes
byte-identical files.

Output folder (:func:`check_output_dir`): mempose-synth never overwrites a file it did not write.
``--out`` must be new, empty, or a dataset of its own (a ``dataset.json`` with ``"generator":
"mempose-synth"``); a split that dataset already holds is replaced only with ``--overwrite``, and
then only its own files (those of the frames in ``<split>_list.txt``) are replaced or removed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import re
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from mempose import conventions
from mempose.cli_common import (
    OneLineParser,
    UsageError,
    add_output_flags,
    add_version,
    positive_int,
    progress_enabled,
    run_cli,
)
from mempose.data.shapes import (
    CATEGORIES,
    GENERATOR_VERSION,
    ShapeInstance,
    instance_name,
    instance_seed,
    make_instance,
)
from mempose.errors import MemPoseError

__all__ = [
    "INTRINSICS_PRESETS",
    "IMAGE_WIDTH",
    "IMAGE_HEIGHT",
    "BACKGROUND_ID",
    "MIN_VISIBLE_PIXELS",
    "METRIC_SIZE_RANGES",
    "RenderCamera",
    "SceneObject",
    "Scene",
    "CameraView",
    "RenderedFrame",
    "compose_scene",
    "sample_view",
    "SceneRenderer",
    "write_frame",
    "SynthUsageError",
    "check_output_dir",
    "generate",
    "main",
]

IMAGE_WIDTH, IMAGE_HEIGHT = 640, 480
#: The cameras ``--intrinsics-preset`` names: REAL275's (``real``) and CAMERA25's (``camera``).
INTRINSICS_PRESETS: dict[str, conventions.Intrinsics] = {
    "real": conventions.REAL275_INTRINSICS,
    "camera": conventions.CAMERA25_INTRINSICS,
}
BACKGROUND_ID = 255
#: Objects with fewer valid-depth mask pixels are not labelled (the DPDN / SPD rule).
MIN_VISIBLE_PIXELS = 64
#: Per category: (which NOCS box axis the range measures, metric range in m). The axis is the
#: object's height (y) for bottle, can, mug, its diameter (x) for bowls and its left-right width (z,
#: the hinge / body width) for laptops and cameras.
METRIC_SIZE_RANGES: dict[str, tuple[int, float, float]] = {
    "bottle": (1, 0.15, 0.30),
    "bowl": (0, 0.12, 0.22),
    "camera": (2, 0.10, 0.16),
    "can": (1, 0.08, 0.16),
    "laptop": (2, 0.25, 0.40),
    "mug": (1, 0.08, 0.12),
}
#: Parts that take the scene's random colour and texture; the others (glass, display, keys, metal)
#: keep the instance's colour.
PAINTABLE_PARTS: dict[str, tuple[str, ...]] = {
    "bottle": ("body", "label"),
    "bowl": ("outer", "inner"),
    "camera": ("body",),
    "can": ("label",),
    "laptop": ("base", "lid"),
    "mug": ("body", "handle"),
}
SPLIT_CODES = {"train": 0, "test": 1}
MAX_DEPTH_M = 4.0
#: A mug's handle counts as visible from this many pixels (and 2 % of the mug's pixels) on.
HANDLE_MIN_PIXELS = 10
_INVALID_ID = 0xFFFFFFFF


# --------------------------------------------------------------------------------------------
# Data types
# --------------------------------------------------------------------------------------------

def preset_intrinsics(name: str) -> conventions.Intrinsics:
    """The intrinsics of a preset of :data:`INTRINSICS_PRESETS`; ValueError naming the presets."""
    if name not in INTRINSICS_PRESETS:
        raise ValueError(f"intrinsics preset must be one of {sorted(INTRINSICS_PRESETS)}, got {name!r}")
    return INTRINSICS_PRESETS[name]


@dataclass(frozen=True)
class RenderCamera:
    """The camera frames are rendered with: its pinhole intrinsics and the image size in pixels."""

    intrinsics: conventions.Intrinsics
    width: int = IMAGE_WIDTH
    height: int = IMAGE_HEIGHT

    @classmethod
    def preset(cls, name: str) -> RenderCamera:
        """A preset's intrinsics (:data:`INTRINSICS_PRESETS`) at the NOCS image size, 640 x 480."""
        return cls(preset_intrinsics(name))

    def pixel_directions(self) -> np.ndarray:
        """(H, W, 3) float64 camera-frame ray directions with z = 1 (so ray parameter = depth z)."""
        k = self.intrinsics
        u = np.arange(self.width, dtype=np.float64)
        v = np.arange(self.height, dtype=np.float64)
        uu, vv = np.meshgrid(u, v)
        return np.stack([(uu - k.cx) / k.fx, (vv - k.cy) / k.fy, np.ones_like(uu)], axis=-1)


def as_render_camera(camera: RenderCamera | conventions.Intrinsics) -> RenderCamera:
    """``camera`` itself, or bare intrinsics at the NOCS image size (640 x 480)."""
    return camera if isinstance(camera, RenderCamera) else RenderCamera(camera)


@dataclass
class Texture:
    """A procedural pattern mixing ``color`` into the base colour by a factor in [0, amount].

    ``kind``: plain | stripes | rings | noise | checker. Evaluated on canonical (NOCS) points for
    objects and on world (x, z) for the table, so it sticks to the surface across views.
    """

    kind: str = "plain"
    color: np.ndarray = field(default_factory=lambda: np.zeros(3, np.float32))
    amount: float = 0.0
    frequency: float = 1.0
    direction: np.ndarray = field(default_factory=lambda: np.array([0.0, 1.0, 0.0]))
    phase: float = 0.0
    sharpness: float = 4.0
    waves: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))


@dataclass
class SceneObject:
    """One placed object.

    Attributes:
        instance_id: mask id (1..n), fixed for the whole scene.
        shape: the canonical mesh.
        scale: metric diagonal of its NOCS box (m).
        rotation: (3, 3) object -> world.
        translation: (3,) world position of the NOCS origin (m).
        part_colors: (P, 3) float32 sRGB colour per part.
        texture: pattern applied to the paintable parts.
        specular: Blinn-Phong weight and exponent.
    """

    instance_id: int
    shape: ShapeInstance
    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    part_colors: np.ndarray
    texture: Texture
    specular: tuple[float, float] = (0.1, 20.0)


@dataclass
class Scene:
    """An arrangement on the table plus its lighting; world frame y up, table at y = 0."""

    objects: list[SceneObject]
    center: np.ndarray  # (3,) centre of the arrangement on the table
    radius: float  # horizontal radius (m) enclosing every footprint
    table_color: np.ndarray
    table_texture: Texture
    light_direction: np.ndarray  # (3,) unit, from the surface toward the light
    light_color: np.ndarray  # (3,) linear intensity
    ambient: np.ndarray  # (3,) linear
    background: tuple[np.ndarray, np.ndarray]  # sRGB colours at the top / bottom of the image
    view_params: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class CameraView:
    """Camera pose: ``rotation`` (3, 3) world -> camera (OpenCV), ``position`` (3,) world."""

    rotation: np.ndarray
    position: np.ndarray

    def world_to_camera(self, points: np.ndarray) -> np.ndarray:
        return (points - self.position) @ self.rotation.T


@dataclass
class RenderedFrame:
    """One rendered frame (in memory; :func:`write_frame` writes its files).

    Attributes:
        color: (H, W, 3) uint8 RGB.
        depth: (H, W) uint16 depth in mm, 0 = no depth.
        mask: (H, W) uint8 instance ids, 255 = background.
        coord: (H, W, 3) float32 NOCS coordinates in [-0.5, 0.5] (0 on background).
        labels: the ``_label.pkl`` dict.
        meta: lines of ``_meta.txt``.
    """

    color: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    coord: np.ndarray
    labels: dict[str, np.ndarray]
    meta: list[str]


# --------------------------------------------------------------------------------------------
# Scene composition
# --------------------------------------------------------------------------------------------

def _rotation_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def _random_srgb(rng: np.random.Generator, sat=(0.25, 0.95), val=(0.3, 0.95)) -> np.ndarray:
    h, s, v = rng.uniform(), rng.uniform(*sat), rng.uniform(*val)
    hsv = np.uint8([[[int(h * 179), int(s * 255), int(v * 255)]]])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32) / 255.0


def _random_texture(rng: np.random.Generator, base: np.ndarray, for_table: bool = False) -> Texture:
    kinds = ["plain", "stripes", "noise", "checker"] + ([] if for_table else ["rings"])
    weights = [0.3, 0.25, 0.25, 0.2] if for_table else [0.3, 0.2, 0.2, 0.1, 0.2]
    kind = str(rng.choice(kinds, p=np.array(weights) / np.sum(weights)))
    if rng.uniform() < 0.5:
        color = np.clip(base * rng.uniform(0.4, 0.8) + rng.uniform(-0.05, 0.05, 3), 0, 1).astype(np.float32)
    else:
        color = _random_srgb(rng)
    direction = rng.normal(size=3)
    if for_table:
        direction[1] = 0.0
    direction /= np.linalg.norm(direction)
    # Frequencies: per NOCS unit for objects, per metre for the table.
    frequency = rng.uniform(4.0, 14.0) if for_table else rng.uniform(2.0, 9.0)
    waves = np.concatenate([rng.normal(size=(4, 3)), rng.uniform(2.0, 12.0, (4, 1)), rng.uniform(0, 2 * np.pi, (4, 1))], 1)
    if for_table:
        waves[:, 1] = 0.0
    return Texture(
        kind=kind,
        color=color,
        amount=float(rng.uniform(0.4, 1.0)),
        frequency=float(frequency),
        direction=direction,
        phase=float(rng.uniform(0, 2 * np.pi)),
        sharpness=float(rng.uniform(1.5, 8.0)),
        waves=waves,
    )


def _place_footprints(rng: np.random.Generator, radii: np.ndarray, margin: float = 0.015) -> np.ndarray:
    """Non-overlapping disc centres (N, 2) on the table for footprints of the given radii."""
    region = 0.05 + 1.1 * math.sqrt(float(np.sum(radii**2)))
    centers: list[np.ndarray] = []
    for r in radii:
        for attempt in range(400):
            if attempt and attempt % 50 == 0:
                region *= 1.15  # crowded: let the arrangement spread
            rho = region * math.sqrt(rng.uniform())
            phi = rng.uniform(0.0, 2.0 * np.pi)
            candidate = np.array([rho * math.cos(phi), rho * math.sin(phi)])
            if all(np.linalg.norm(candidate - c) >= r + r_other + margin for c, r_other in zip(centers, radii)):
                break
        else:
            # Never found room: put it just outside everything placed so far.
            reach = max(np.linalg.norm(c) + r_other for c, r_other in zip(centers, radii))
            candidate = np.array([math.cos(phi), math.sin(phi)]) * (reach + r + margin)
        centers.append(candidate)
    return np.array(centers)


def compose_scene(
    rng: np.random.Generator,
    split: str = "train",
    instances_per_category: int = 32,
    mug_origin: str = "body",
    num_objects: int | None = None,
    categories: Sequence[str] | None = None,
) -> Scene:
    """Draw one table-top arrangement.

    Args:
        rng: the scene's generator (all randomness of the scene comes from it).
        split: instance pool to draw from (``instance_seed(split, k)``, k < instances_per_category).
        instances_per_category: pool size per category.
        mug_origin: forwarded to :func:`make_instance`.
        num_objects: 3-6 when None.
        categories: force these categories (tests); distinct random ones when None.
    """
    if categories is None:
        count = int(rng.integers(3, 7)) if num_objects is None else int(num_objects)
        categories = [CATEGORIES[i] for i in rng.choice(len(CATEGORIES), size=count, replace=count > len(CATEGORIES))]
    drafts = []
    for category in categories:
        k = int(rng.integers(instances_per_category))
        shape = make_instance(category, instance_seed(split, k), mug_origin)
        axis, lo, hi = METRIC_SIZE_RANGES[category]
        scale = float(rng.uniform(lo, hi) / shape.sizes[axis])
        rotation = _rotation_y(rng.uniform(0.0, 2.0 * np.pi))
        if category in ("mug", "camera") and rng.uniform() < 0.25:
            tilt_dir = rng.uniform(0.0, 2.0 * np.pi)
            tilt_axis = np.array([math.cos(tilt_dir), 0.0, math.sin(tilt_dir)])  # horizontal
            rotation = _axis_angle(tilt_axis, np.deg2rad(rng.uniform(3.0, 12.0))) @ rotation
        placed = scale * shape.vertices @ rotation.T
        lift = -placed[:, 1].min()  # lowest point on the table
        footprint = float(np.hypot(placed[:, 0], placed[:, 2]).max())
        drafts.append((shape, scale, rotation, lift, footprint))

    # Big footprints first so they find room; ids follow that order.
    order = sorted(range(len(drafts)), key=lambda i: -drafts[i][4])
    drafts = [drafts[i] for i in order]
    radii = np.array([d[4] for d in drafts])
    centers = _place_footprints(rng, radii)
    objects = []
    for index, ((shape, scale, rotation, lift, _), (x, z)) in enumerate(zip(drafts, centers)):
        part_colors = shape.part_colors.copy()
        for part in PAINTABLE_PARTS[shape.category]:
            if rng.uniform() < 0.6:
                part_colors[shape.part_names.index(part)] = _random_srgb(rng)
        base = part_colors[shape.part_names.index(PAINTABLE_PARTS[shape.category][0])]
        objects.append(
            SceneObject(
                instance_id=index + 1,
                shape=shape,
                scale=scale,
                rotation=rotation,
                translation=np.array([x, lift, z]),
                part_colors=part_colors,
                texture=_random_texture(rng, base),
                specular=(float(rng.uniform(0.0, 0.6)), float(rng.uniform(8.0, 80.0))),
            )
        )
    center_xz = centers.mean(0)
    radius = float(max(np.linalg.norm(c - center_xz) + r for c, r in zip(centers, radii)))

    table_color = _random_srgb(rng, sat=(0.0, 0.6), val=(0.25, 0.9))
    elevation = np.deg2rad(rng.uniform(35.0, 85.0))
    azimuth = rng.uniform(0.0, 2.0 * np.pi)
    light_direction = np.array([math.cos(elevation) * math.sin(azimuth), math.sin(elevation), math.cos(elevation) * math.cos(azimuth)])
    tint = 1.0 + rng.uniform(-0.08, 0.08, 3)
    top = _random_srgb(rng, sat=(0.0, 0.4), val=(0.1, 0.6))
    return Scene(
        objects=objects,
        center=np.array([center_xz[0], 0.0, center_xz[1]]),
        radius=radius,
        table_color=table_color,
        table_texture=_random_texture(rng, table_color, for_table=True),
        light_direction=light_direction,
        light_color=(rng.uniform(0.7, 1.25) * tint).astype(np.float64),
        ambient=(rng.uniform(0.12, 0.35) * tint).astype(np.float64),
        background=(top, np.clip(top * rng.uniform(0.6, 1.4), 0, 1)),
        view_params=dict(
            azimuth=float(rng.uniform(0.0, 2.0 * np.pi)),
            azimuth_step=float(np.deg2rad(rng.uniform(8.0, 30.0)) * rng.choice([-1.0, 1.0])),
            elevation=float(rng.uniform(20.0, 60.0)),
            distance=float(rng.uniform(0.0, 1.0)),  # fraction of the way from the nearest fit to 1.2 m
        ),
    )


def _look_at(position: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """World -> camera rotation (OpenCV axes) for a camera at ``position`` looking at ``target``."""
    forward = target - position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.array([0.0, 1.0, 0.0]))  # world y is up
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    if roll:
        rotation = _axis_angle(np.array([0.0, 0.0, 1.0]), roll) @ rotation
    return rotation


def sample_view(rng: np.random.Generator, scene: Scene, frame_index: int,
                camera: RenderCamera | conventions.Intrinsics) -> CameraView:
    """The ``frame_index``-th view of a scene: 0.4-1.2 m away, 20-60 deg down, sweeping in azimuth."""
    camera = as_render_camera(camera)
    params = scene.view_params
    k = camera.intrinsics
    half_fov = math.atan(min(camera.width / 2.0 / k.fx, camera.height / 2.0 / k.fy))
    # Close enough to see detail, far enough that most of the arrangement fits the image.
    near = min(1.2, max(0.4, 0.75 * scene.radius / math.tan(half_fov)))
    distance = near + (1.2 - near) * params["distance"] + rng.normal(0.0, 0.04)
    distance = float(np.clip(distance, 0.4, 1.2))
    elevation = np.deg2rad(np.clip(params["elevation"] + rng.normal(0.0, 5.0), 20.0, 60.0))
    azimuth = params["azimuth"] + frame_index * params["azimuth_step"] + rng.normal(0.0, np.deg2rad(3.0))
    heights = [o.translation[1] for o in scene.objects]
    target = scene.center + np.array([rng.normal(0, 0.03), float(np.mean(heights)) * 0.8, rng.normal(0, 0.03)])
    offset = np.array([math.cos(elevation) * math.sin(azimuth), math.sin(elevation), math.cos(elevation) * math.cos(azimuth)])
    position = target + distance * offset
    return CameraView(rotation=_look_at(position, target, rng.normal(0.0, np.deg2rad(3.0))), position=position)


# --------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------

def _pattern(points: np.ndarray, texture: Texture) -> np.ndarray:
    """(N,) mixing factor in [0, 1] of the texture colour at ``points`` (N, 3)."""
    kind = texture.kind
    if kind == "plain" or len(points) == 0:
        return np.zeros(len(points))
    if kind == "stripes":
        s = np.sin(2.0 * np.pi * (points @ texture.direction * texture.frequency) + texture.phase)
        return 1.0 / (1.0 + np.exp(-texture.sharpness * s))
    if kind == "rings":
        angle = np.arctan2(points[:, 2], points[:, 0])
        s = np.sin(angle * max(1, round(texture.frequency)) + texture.phase + points[:, 1] * texture.frequency)
        return 1.0 / (1.0 + np.exp(-texture.sharpness * s))
    if kind == "noise":
        acc = np.zeros(len(points))
        for wave in texture.waves:
            acc += np.sin(points @ wave[:3] * wave[3] + wave[4])
        return 0.5 + 0.5 * np.tanh(acc / 2.0)
    if kind == "checker":
        cells = np.floor(points * texture.frequency).astype(np.int64)
        return ((cells.sum(axis=1)) % 2).astype(np.float64)
    raise ValueError(f"unknown texture kind {kind!r}")


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """Gamma-2.2 decode (float32)."""
    return np.power(np.clip(np.asarray(c, np.float32), 0.0, 1.0), np.float32(2.2))


_ENCODE_LEVELS = 4096
_ENCODE_LUT = np.round(255.0 * np.linspace(0.0, 1.0, _ENCODE_LEVELS) ** (1.0 / 2.2)).astype(np.uint8)
_ENCODE_LUT_F = (np.linspace(0.0, 1.0, _ENCODE_LEVELS) ** (1.0 / 2.2)).astype(np.float32)


def _lut_index(c: np.ndarray) -> np.ndarray:
    return np.round(np.clip(c, 0.0, 1.0) * (_ENCODE_LEVELS - 1)).astype(np.int32)


def _linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """Gamma-2.2 encode through a 4096-entry table (float32 in [0, 1])."""
    return _ENCODE_LUT_F[_lut_index(c)]


def _linear_to_srgb8(c: np.ndarray) -> np.ndarray:
    """Gamma-2.2 encode straight to uint8."""
    return _ENCODE_LUT[_lut_index(c)]


class SceneRenderer:
    """Ray caster for one arrangement (the BVH is built once and serves every view).

    Geometry 0 is the table (a 4 m x 4 m square at y = 0 around the arrangement); geometry i >= 1 is
    ``scene.objects[i - 1]``.
    """

    def __init__(self, scene: Scene, table_half_size: float = 2.0):
        import open3d as o3d  # lazy: importing mempose.data.shapes stays cheap

        self._o3d = o3d
        self.scene = scene
        self.raycaster = o3d.t.geometry.RaycastingScene()
        cx, cz = scene.center[0], scene.center[2]
        h = table_half_size
        table_v = np.array([[cx - h, 0.0, cz - h], [cx + h, 0.0, cz - h], [cx + h, 0.0, cz + h], [cx - h, 0.0, cz + h]], np.float32)
        table_t = np.array([[0, 2, 1], [0, 3, 2]], np.uint32)  # normal +y
        self.raycaster.add_triangles(o3d.core.Tensor(table_v), o3d.core.Tensor(table_t))
        for obj in scene.objects:
            world = obj.scale * obj.shape.vertices @ obj.rotation.T + obj.translation
            self.raycaster.add_triangles(
                o3d.core.Tensor(world.astype(np.float32)), o3d.core.Tensor(obj.shape.triangles.astype(np.uint32))
            )
        self.geometry_to_instance = np.array([BACKGROUND_ID] + [o.instance_id for o in scene.objects], np.int64)

    def cast(self, view: CameraView, camera: RenderCamera | conventions.Intrinsics) -> dict[str, np.ndarray]:
        """Cast one ray per pixel.

        Returns (H, W[, k]) arrays: ``t_hit`` (= camera-frame z, inf on a miss), ``geometry_ids``,
        ``primitive_ids``, ``primitive_uvs``, ``primitive_normals`` (world frame) and
        ``directions`` (float64 world-frame ray directions, camera z component 1).
        """
        o3d = self._o3d
        directions_cam = as_render_camera(camera).pixel_directions()
        directions = directions_cam @ view.rotation  # camera -> world (row vectors: d_w = R^T d_c)
        origins = np.broadcast_to(view.position, directions.shape)
        rays = np.concatenate([origins, directions], axis=-1).astype(np.float32)
        hits = self.raycaster.cast_rays(o3d.core.Tensor(rays))
        out = {key: value.numpy() for key, value in hits.items()}
        out["directions"] = directions
        return out

    def visible_counts(self, hits: dict[str, np.ndarray]) -> np.ndarray:
        """(n_objects,) pixels hit per object."""
        ids = hits["geometry_ids"].astype(np.int64)
        ids = ids[ids != _INVALID_ID]
        return np.bincount(ids, minlength=len(self.geometry_to_instance))[1:]

    def render(
        self,
        view: CameraView,
        camera: RenderCamera | conventions.Intrinsics,
        rng: np.random.Generator,
        noise: bool = True,
        hits: dict[str, np.ndarray] | None = None,
    ) -> RenderedFrame:
        """Render a frame from ``view``; ``rng`` drives only the sensor corruptions."""
        scene = self.scene
        if hits is None:
            hits = self.cast(view, camera)
        h, w = hits["t_hit"].shape
        # Work on the flat list of hit pixels; shading in float32, NOCS in float64.
        t_all = hits["t_hit"].reshape(-1)
        geometry_all = hits["geometry_ids"].reshape(-1)
        hit = (geometry_all != _INVALID_ID) & np.isfinite(t_all) & (t_all < MAX_DEPTH_M)
        pix = np.flatnonzero(hit)
        t_hit = t_all[pix].astype(np.float64)
        geometry = geometry_all[pix].astype(np.int64)
        prim = hits["primitive_ids"].reshape(-1)[pix].astype(np.int64)
        uvs = hits["primitive_uvs"].reshape(-1, 2)[pix].astype(np.float64)
        directions = hits["directions"].reshape(-1, 3)[pix]
        normals = hits["primitive_normals"].reshape(-1, 3)[pix]
        # Two-sided shading: the normal faces the camera.
        facing = np.einsum("ij,ij->i", normals, directions) > 0
        normals[facing] *= -1.0
        world_points = view.position + t_hit[:, None] * directions

        count = len(pix)
        instance = np.full(count, BACKGROUND_ID, np.int64)
        coord = np.zeros((count, 3), np.float64)
        albedo = np.zeros((count, 3), np.float32)  # linear RGB
        spec_weight = np.zeros(count, np.float32)
        spec_power = np.ones(count, np.float32)
        handle_pixels: dict[int, int] = {}

        table = geometry == 0
        tp = world_points[table]
        table_points = np.stack([tp[:, 0], np.zeros(len(tp)), tp[:, 2]], axis=1)
        m = (_pattern(table_points, scene.table_texture) * scene.table_texture.amount).astype(np.float32)[:, None]
        albedo[table] = _srgb_to_linear(scene.table_color) * (1 - m) + _srgb_to_linear(scene.table_texture.color) * m
        spec_weight[table], spec_power[table] = 0.08, 12.0

        for g, obj in enumerate(scene.objects, start=1):
            sel = np.flatnonzero(geometry == g)
            if not len(sel):
                continue
            shape = obj.shape
            tri = shape.triangles[prim[sel]]
            u, v = uvs[sel, 0:1], uvs[sel, 1:2]
            nocs = (1.0 - u - v) * shape.vertices[tri[:, 0]] + u * shape.vertices[tri[:, 1]] + v * shape.vertices[tri[:, 2]]
            coord[sel] = nocs
            instance[sel] = obj.instance_id
            part = shape.part_ids[prim[sel]]
            paintable = np.isin(part, [shape.part_names.index(p) for p in PAINTABLE_PARTS[shape.category]])
            mix = (_pattern(nocs, obj.texture) * obj.texture.amount * paintable).astype(np.float32)[:, None]
            colors = _srgb_to_linear(obj.part_colors)[part]
            albedo[sel] = colors * (1 - mix) + _srgb_to_linear(obj.texture.color) * mix
            spec_weight[sel], spec_power[sel] = obj.specular
            if shape.category == "mug":
                handle_pixels[obj.instance_id] = int(np.sum(part == shape.part_names.index("handle")))

        # Shading in linear RGB: ambient + shadowed Lambert + Blinn-Phong.
        light = scene.light_direction.astype(np.float32)
        lambert = np.clip(normals @ light, 0.0, None)
        lit = np.flatnonzero(lambert > 0)
        shadow = np.zeros(count, bool)
        if len(lit):
            origins = world_points[lit] + 1e-4 * normals[lit]
            shadow_rays = np.concatenate([origins, np.broadcast_to(light, origins.shape)], 1).astype(np.float32)
            shadow[lit] = self.raycaster.test_occlusions(self._o3d.core.Tensor(shadow_rays)).numpy()
        direct = (lambert * ~shadow).astype(np.float32)
        view_dir = -directions / np.linalg.norm(directions, axis=1, keepdims=True)
        half = light + view_dir
        half /= np.linalg.norm(half, axis=1, keepdims=True)
        cos_half = np.clip(np.einsum("ij,ij->i", normals, half), 0.0, 1.0).astype(np.float32)
        specular = spec_weight * np.power(cos_half, spec_power) * direct
        light_color = scene.light_color.astype(np.float32)
        shaded = albedo * (scene.ambient.astype(np.float32) + direct[:, None] * light_color) + specular[:, None] * light_color

        top, bottom = scene.background
        ramp = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None, None]
        linear = np.broadcast_to(_srgb_to_linear(top * (1 - ramp) + bottom * ramp), (h, w, 3)).reshape(-1, 3).copy()
        linear[pix] = shaded
        if noise:
            # Sensor noise in the encoded domain, as cameras add it after the tone curve.
            color = _linear_to_srgb(linear).reshape(h, w, 3)
            color = color + np.float32(rng.uniform(1.0, 4.0) / 255.0) * rng.standard_normal(color.shape, dtype=np.float32)
            if rng.uniform() < 0.5:
                color = cv2.GaussianBlur(color, (3, 3), rng.uniform(0.4, 0.9))
            color8 = np.clip(np.round(color * 255.0), 0, 255).astype(np.uint8)
        else:
            color8 = _linear_to_srgb8(linear).reshape(h, w, 3)

        depth_m = np.zeros(h * w)
        depth_m[pix] = t_hit
        depth_m = depth_m.reshape(h, w)
        if noise:
            cos_view = np.ones(h * w, np.float32)
            cos_view[pix] = np.abs(np.einsum("ij,ij->i", normals, view_dir))
            depth_m = _corrupt_depth(depth_m, cos_view.reshape(h, w), rng)
        depth_mm = np.clip(np.round(depth_m * 1000.0), 0, 65535).astype(np.uint16)

        instance_map = np.full(h * w, BACKGROUND_ID, np.int64)
        instance_map[pix] = instance
        coord_map = np.zeros((h * w, 3), np.float64)
        coord_map[pix] = coord
        instance, coord = instance_map.reshape(h, w), coord_map.reshape(h, w, 3)
        return self._finish(view, instance, coord, color8, depth_mm, handle_pixels)

    def _finish(self, view, instance, coord, color8, depth_mm, handle_pixels) -> RenderedFrame:
        """Drop objects with < MIN_VISIBLE_PIXELS valid pixels, then build labels and meta."""
        records = []
        for obj in self.scene.objects:
            sel = instance == obj.instance_id
            if not sel.any():
                continue
            if np.count_nonzero(sel & (depth_mm > 0)) < MIN_VISIBLE_PIXELS:
                instance[sel] = BACKGROUND_ID  # unlabelled: not an instance of this frame
                coord[sel] = 0.0
                continue
            rows, cols = np.nonzero(sel)
            bbox = [rows.min(), cols.min(), rows.max() + 1, cols.max() + 1]  # y1, x1, y2, x2 (exclusive)
            rotation = view.rotation @ obj.rotation
            translation = view.rotation @ (obj.translation - view.position)
            visible = 1
            if obj.shape.category == "mug":
                pixels = handle_pixels.get(obj.instance_id, 0)
                visible = int(pixels >= max(HANDLE_MIN_PIXELS, 0.02 * np.count_nonzero(sel)))
            records.append((obj, bbox, rotation, translation, visible))
        n = len(records)
        labels = {
            "instance_ids": np.array([r[0].instance_id for r in records], np.int32),
            "class_ids": np.array([r[0].shape.class_id for r in records], np.int32),
            "bboxes": np.array([r[1] for r in records], np.int32).reshape(n, 4),
            "model_list": np.array([r[0].shape.name for r in records], dtype="<U32"),
            "translations": np.array([r[3] for r in records], np.float32).reshape(n, 3),
            "rotations": np.array([r[2] for r in records], np.float32).reshape(n, 3, 3),
            "scales": np.array([r[0].scale for r in records], np.float32),
            "sizes": np.array([r[0].shape.sizes for r in records], np.float32).reshape(n, 3),
            "handle_visibility": np.array([r[4] for r in records], np.int32),
        }
        meta = [f"{r[0].instance_id} {r[0].shape.class_id} {r[0].shape.name}" for r in records]
        return RenderedFrame(color=color8, depth=depth_mm, mask=instance.astype(np.uint8), coord=coord.astype(np.float32), labels=labels, meta=meta)


def depth_jumps(depth: np.ndarray, missing: float = 10.0) -> np.ndarray:
    """(H, W) largest |z - z_left| / |z - z_up| of each pixel (missing depth counts as ``missing`` m).

    Each pixel gets the jump to its left and upper neighbour; the first row / column only the one
    that exists.
    """
    far = np.where(depth > 0, depth, missing)
    jump = np.zeros(depth.shape)
    jump[:, 1:] = np.abs(np.diff(far, axis=1))
    jump[1:, :] = np.maximum(jump[1:, :], np.abs(np.diff(far, axis=0)))
    return jump


def depth_edges(depth: np.ndarray) -> np.ndarray:
    """(H, W) bool: depth discontinuities, jumps above 1 cm + 2 % of the depth."""
    far = np.where(depth > 0, depth, 10.0)
    return depth_jumps(depth) > 0.01 + 0.02 * far


def _corrupt_depth(depth: np.ndarray, cos_view: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Sensor model on a (H, W) metric depth map (0 = none); returns a new map."""
    h, w = depth.shape
    valid = depth > 0
    # Axial noise ~1.5 mm at 0.5 m, ~3 mm at 1 m, plus a smooth low-frequency wobble.
    sigma = 1.0e-3 + 2.0e-3 * depth**2
    wobble = cv2.resize(rng.normal(0.0, 0.5e-3, (12, 16)), (w, h), interpolation=cv2.INTER_CUBIC)
    noisy = depth + rng.normal(0.0, 1.0, depth.shape) * sigma + wobble
    drop = np.zeros((h, w), bool)
    # Missing pixels at depth discontinuities (stereo / ToF sensors lose them), a few px wide.
    edges = depth_edges(depth).astype(np.uint8)
    edges = cv2.dilate(edges, np.ones((3, 3), np.uint8), iterations=int(rng.integers(1, 3))).astype(bool)
    drop |= edges & (rng.uniform(size=(h, w)) < rng.uniform(0.3, 0.8))
    # Grazing angles return nothing.
    drop |= (cos_view < 0.12) & (rng.uniform(size=(h, w)) < 0.8)
    # Small hole blobs and scattered missing pixels.
    blobs = np.zeros((h, w), np.uint8)
    for _ in range(int(rng.integers(2, 13))):
        center = (int(rng.integers(w)), int(rng.integers(h)))
        axes = (int(rng.integers(2, 10)), int(rng.integers(2, 10)))
        cv2.ellipse(blobs, center, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    drop |= blobs.astype(bool)
    drop |= rng.uniform(size=(h, w)) < rng.uniform(0.001, 0.01)
    return np.where(valid & ~drop & (noisy > 0), noisy, 0.0)


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------

def encode_coord(coord: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """NOCS (H, W, 3) in [-0.5, 0.5] -> the ``_coord.png`` BGR uint8 array (z stored flipped)."""
    c = np.clip(coord + 0.5, 0.0, 1.0)
    c[..., 2] = 1.0 - c[..., 2]
    rgb = np.round(c * 255.0).astype(np.uint8)
    rgb[mask == BACKGROUND_ID] = 0
    return rgb[..., ::-1].copy()


#: The files :func:`write_frame` writes per frame (``<stem><suffix>``).
FRAME_SUFFIXES = ("_color.png", "_depth.png", "_mask.png", "_coord.png", "_meta.txt", "_label.pkl")


def write_frame(stem: str | os.PathLike, frame: RenderedFrame) -> None:
    """Write ``<stem>_color.png``, ``_depth.png``, ``_mask.png``, ``_coord.png``, ``_meta.txt``,
    ``_label.pkl`` in the formats of docs/data_formats.md."""
    stem = str(stem)
    Path(stem).parent.mkdir(parents=True, exist_ok=True)
    ok = cv2.imwrite(stem + "_color.png", frame.color[..., ::-1].copy())
    ok &= cv2.imwrite(stem + "_depth.png", frame.depth)
    ok &= cv2.imwrite(stem + "_mask.png", np.repeat(frame.mask[..., None], 3, axis=2))
    ok &= cv2.imwrite(stem + "_coord.png", encode_coord(frame.coord, frame.mask))
    if not ok:
        raise OSError(f"cv2.imwrite failed for {stem}")
    with open(stem + "_meta.txt", "w") as f:
        f.write("".join(line + "\n" for line in frame.meta))
    with open(stem + "_label.pkl", "wb") as f:
        pickle.dump(frame.labels, f, protocol=4)


# --------------------------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------------------------

def scene_rng(seed: int, split: str, scene_index: int) -> np.random.Generator:
    """Generator of scene ``scene_index``: independent of how many scenes come before it."""
    return np.random.default_rng([int(seed), SPLIT_CODES[split], int(scene_index), 0x5C3E])


def render_scene_frames(
    scene: Scene,
    rng: np.random.Generator,
    num_frames: int,
    camera: RenderCamera | conventions.Intrinsics,
    noise: bool = True,
    max_view_tries: int = 6,
) -> Iterator[RenderedFrame]:
    """Yield ``num_frames`` views of a scene, re-drawing a view that shows too few objects."""
    camera = as_render_camera(camera)
    renderer = SceneRenderer(scene)
    # Sensor noise gets its own stream so the views do not depend on ``noise``.
    sensor_rng = np.random.default_rng(int(rng.integers(2**63)))
    want = max(1, math.ceil(len(scene.objects) / 2))
    for index in range(num_frames):
        best = None
        for _ in range(max_view_tries):
            view = sample_view(rng, scene, index, camera)
            hits = renderer.cast(view, camera)
            shown = int(np.sum(renderer.visible_counts(hits) >= MIN_VISIBLE_PIXELS))
            if best is None or shown > best[0]:
                best = (shown, view, hits)
            if shown >= want:
                break
        yield renderer.render(best[1], camera, sensor_rng, noise=noise, hits=best[2])


class SynthUsageError(ValueError, MemPoseError):
    """Bad arguments or an output folder mempose-synth must not write into (exit status 2)."""


def _load_dataset_json(path: Path) -> dict:
    """The ``dataset.json`` of a mempose-synth dataset, or {} when the file is absent."""
    if not path.exists():
        return {}
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, ValueError) as exc:
        raise SynthUsageError(f"--out {path.parent}: cannot read its dataset.json ({exc})") from None
    if not isinstance(data, dict) or data.get("generator") != "mempose-synth" or not isinstance(
            data.get("splits", {}), dict):
        raise SynthUsageError(f"--out {path.parent}: its dataset.json was not written by mempose-synth; "
                              f"choose an empty or new folder")
    return data


def _scene_stems(split: str, frames: int, frames_per_scene: int) -> list[list[str]]:
    """The frame stems a run writes, scene by scene: ``<split>/scene_<k>/<i:04d>`` (k from 1)."""
    scenes = []
    for scene_index in range(1, math.ceil(frames / frames_per_scene) + 1):
        count = min(frames_per_scene, frames - (scene_index - 1) * frames_per_scene)
        scenes.append([f"{split}/scene_{scene_index}/{i:04d}" for i in range(count)])
    return scenes


def _own_stems(out: Path, split: str) -> list[str]:
    """The stems of ``<split>_list.txt`` that have the shape mempose-synth writes (nothing else is its own)."""
    list_file = out / f"{split}_list.txt"
    if not list_file.is_file():
        return []
    pattern = re.compile(rf"{re.escape(split)}/scene_[0-9]+/[0-9]{{4}}")
    return [line for line in list_file.read_text().splitlines() if pattern.fullmatch(line)]


def check_output_dir(out: str | os.PathLike, split: str, frames: int, frames_per_scene: int,
                     overwrite: bool = False) -> list[str]:
    """Refuse an output folder that would make mempose-synth overwrite files it did not write.

    Returns:
        The frame stems of an earlier run of this split that the new run does not rewrite (its own,
        removed by :func:`generate` with ``overwrite``).

    Raises:
        SynthUsageError: ``out`` is a file; a non-empty folder without mempose-synth's dataset.json;
            an existing split without ``overwrite``; or a file this run would write that is not one
            of the earlier run's.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SynthUsageError(f"--out {out}: exists and is not a folder")
    if not out.exists() or not any(out.iterdir()):
        return []
    if not (out / "dataset.json").is_file():
        raise SynthUsageError(f"--out {out}: not empty and not a mempose-synth dataset (no dataset.json of its "
                              f"own); choose an empty or new folder")
    dataset = _load_dataset_json(out / "dataset.json")
    split_exists = split in dataset.get("splits", {}) or (out / split).exists() or (out / f"{split}_list.txt").exists()
    if split_exists and not overwrite:
        raise SynthUsageError(f"--out {out}: already holds a '{split}' split; pass --overwrite to replace it")
    own = set(_own_stems(out, split))
    new = [stem for scene in _scene_stems(split, frames, frames_per_scene) for stem in scene]
    for stem in new:
        for suffix in FRAME_SUFFIXES:
            target = out / (stem + suffix)
            if (target.exists() or target.is_symlink()) and stem not in own:
                raise SynthUsageError(f"--out {out}: {target} exists and is not a file of this dataset's "
                                      f"{split}_list.txt; mempose-synth does not overwrite it")
    return sorted(own - set(new))


def _remove_frames(out: Path, stems: Sequence[str]) -> None:
    """Delete the files of earlier frames of this dataset (and their scene folders once empty)."""
    for stem in stems:
        for suffix in FRAME_SUFFIXES:
            target = out / (stem + suffix)
            if target.is_file() and not target.is_symlink():
                target.unlink()
        try:
            (out / stem).parent.rmdir()
        except OSError:  # not empty: other frames or files of the user's
            pass


def generate(
    out_dir: str | os.PathLike,
    frames: int,
    seed: int = 0,
    split: str = "train",
    intrinsics_preset: str = "real",
    frames_per_scene: int = 6,
    instances_per_category: int = 32,
    noise: bool = True,
    mug_origin: str = "body",
    progress: bool = True,
    overwrite: bool = False,
) -> dict:
    """Write ``frames`` frames of ``split`` under ``out_dir`` (NOCS layout); returns a summary.

    Layout: ``<out>/<split>/scene_<k>/<i:04d>_*`` (k from 1), ``<out>/<split>_list.txt`` (stems
    relative to ``out``) and ``<out>/dataset.json`` (per split: seed, ``camera`` (the intrinsics preset's
    name) and ``intrinsics``, counts, instances).
    ``out_dir`` is checked first by :func:`check_output_dir` (``overwrite``: replace an existing
    split of this dataset, removing its frames that the new run does not rewrite).

    Raises:
        SynthUsageError: bad arguments or output folder, before anything is written.
    """
    if split not in SPLIT_CODES:
        raise SynthUsageError(f"split must be 'train' or 'test', got {split!r}")
    if frames < 1 or frames_per_scene < 1 or instances_per_category < 1:
        raise SynthUsageError("frames, frames_per_scene and instances_per_category must be >= 1")
    try:
        camera = RenderCamera.preset(intrinsics_preset)
    except ValueError as exc:
        raise SynthUsageError(str(exc)) from None
    stale = check_output_dir(out_dir, split, frames, frames_per_scene, overwrite)
    from tqdm import tqdm

    out = Path(out_dir)
    _remove_frames(out, stale)
    start = time.perf_counter()
    stems: list[str] = []
    objects_per_category = {c: 0 for c in CATEGORIES}
    used_instances = {c: set() for c in CATEGORIES}
    scene_stems = _scene_stems(split, frames, frames_per_scene)
    num_scenes = len(scene_stems)
    bar = tqdm(total=frames, unit="frame", desc=f"mempose-synth {split}", disable=not progress, file=sys.stderr)
    for scene_index, planned in enumerate(scene_stems, start=1):
        rng = scene_rng(seed, split, scene_index)
        scene = compose_scene(rng, split, instances_per_category, mug_origin)
        for stem, frame in zip(planned, render_scene_frames(scene, rng, len(planned), camera, noise=noise)):
            write_frame(out / stem, frame)
            stems.append(stem)
            for class_id, name in zip(frame.labels["class_ids"], frame.labels["model_list"]):
                category = CATEGORIES[int(class_id) - 1]
                objects_per_category[category] += 1
                used_instances[category].add(str(name))
            bar.update(1)
    bar.close()
    seconds = time.perf_counter() - start

    with open(out / f"{split}_list.txt", "w") as f:
        f.write("".join(s + "\n" for s in stems))
    dataset_path = out / "dataset.json"
    dataset = _load_dataset_json(dataset_path)
    dataset.update(generator="mempose-synth", generator_version=GENERATOR_VERSION)
    dataset.setdefault("splits", {})[split] = {
        "seed": int(seed),
        "camera": intrinsics_preset,
        "intrinsics": camera.intrinsics.to_dict(),
        "frames": len(stems),
        "scenes": num_scenes,
        "frames_per_scene": frames_per_scene,
        "noise": bool(noise),
        "mug_origin": mug_origin,
        "objects_per_category": objects_per_category,
        "instance_pool": {
            c: [instance_name(c, instance_seed(split, k)) for k in range(instances_per_category)] for c in CATEGORIES
        },
        "instances_used": {c: sorted(used_instances[c]) for c in CATEGORIES},
    }
    with open(dataset_path, "w") as f:
        json.dump(dataset, f, indent=1, sort_keys=True)
        f.write("\n")
    return {
        "frames": len(stems),
        "scenes": num_scenes,
        "objects_per_category": objects_per_category,
        "seconds": seconds,
        "seconds_per_frame": seconds / max(1, len(stems)),
        "list_file": str(out / f"{split}_list.txt"),
    }


PROG = "mempose-synth"


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=PROG,
        description="Render synthetic table-top scenes of the 6 NOCS categories in the NOCS file layout "
                    "(CPU, open3d). Never overwrites a file it did not write.",
    )
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output root, new or empty or a dataset of mempose-synth's own; frames go to "
                             "DIR/SPLIT/scene_K/")
    parser.add_argument("--frames", type=positive_int, required=True, metavar="N", help="number of frames to write")
    parser.add_argument("--seed", type=int, default=0, metavar="S",
                        help="scene seed (the object instances depend only on the split)")
    parser.add_argument("--split", choices=sorted(SPLIT_CODES), default="train", metavar="SPLIT",
                        help="which instance pool the objects come from (train and test never share one)")
    parser.add_argument("--intrinsics-preset", choices=sorted(INTRINSICS_PRESETS), default=None, metavar="NAME",
                        help="the camera rendered with, 640x480: real = REAL275's intrinsics, camera = "
                             "CAMERA25's (default: real)")
    # Deprecated spelling of --intrinsics-preset (mempose-run's --camera is a JSON file, not a preset).
    parser.add_argument("--camera", choices=sorted(INTRINSICS_PRESETS), default=None, help=argparse.SUPPRESS)
    parser.add_argument("--frames-per-scene", type=positive_int, default=6, metavar="N",
                        help="views of one arrangement")
    parser.add_argument("--instances-per-category", type=positive_int, default=32, metavar="N",
                        help="instance pool size per category and split")
    parser.add_argument("--mug-origin", choices=("body", "box"), default="body", metavar="ORIGIN",
                        help="mug frame: body = its body axis (DPDN/SPD labels), box = its tight box "
                             "(original NOCS)")
    parser.add_argument("--no-noise", action="store_true", help="no depth noise, holes or image noise")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace a split this dataset already holds (only files mempose-synth wrote)")
    add_output_flags(parser)
    add_version(parser)
    return parser


def _intrinsics_preset(args: argparse.Namespace) -> str:
    """The preset --intrinsics-preset (or the deprecated --camera) names; UsageError when they disagree."""
    if args.camera is not None:
        if args.intrinsics_preset not in (None, args.camera):
            raise UsageError(f"--camera {args.camera} and --intrinsics-preset {args.intrinsics_preset} disagree; "
                             f"give only --intrinsics-preset")
        if not args.quiet:
            print(f"{PROG}: --camera is deprecated, use --intrinsics-preset {args.camera}", file=sys.stderr)
        return args.camera
    return args.intrinsics_preset or "real"


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    preset = _intrinsics_preset(args)
    try:
        summary = generate(
            args.out,
            args.frames,
            seed=args.seed,
            split=args.split,
            intrinsics_preset=preset,
            frames_per_scene=args.frames_per_scene,
            instances_per_category=args.instances_per_category,
            noise=not args.no_noise,
            mug_origin=args.mug_origin,
            progress=progress_enabled(args),
            overwrite=args.overwrite,
        )
    except SynthUsageError as exc:
        raise UsageError(str(exc)) from None
    print(f"{PROG}: wrote {summary['frames']} frames ({summary['scenes']} scenes) of '{args.split}' to {args.out}")
    if not args.quiet:
        per_category = ", ".join(f"{c} {n}" for c, n in summary["objects_per_category"].items())
        print(f"  labelled objects per category: {per_category}\n"
              f"  {summary['seconds']:.1f} s ({summary['seconds_per_frame']:.3f} s/frame); "
              f"list: {summary['list_file']}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point ``mempose-synth``: exit 0, or 2 with one line on stderr for a usage error."""
    return run_cli(PROG, lambda: _main(argv))


if __name__ == "__main__":
    raise SystemExit(main())
