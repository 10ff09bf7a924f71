"""Procedural triangle meshes of the six NOCS categories, normalised to the NOCS canonical frame.

Every generator is a pure function of a seed: ``make_instance("mug", 7)`` always returns the same
mesh, and ``instance_seed(split, k)`` hands out disjoint seed sets to the train and test splits
(train uses even seeds, test odd ones), so the two splits never share an instance.

Canonical frame (the one the CAMERA25 / REAL275 models and their DPDN / SPD labels use)
---------------------------------------------------------------------------------------
Right-handed, column vectors, NOCS units (the box diagonal is 1):

* **+y is up.** It is the symmetry axis of bottle, bowl, can and mug, and every generator builds
  its object standing on its base.
* **+x is the object's front.** NOCS kept the ShapeNetCore v1 alignment (up +Y, front +X, bilateral
  symmetry plane X-Y), so z is the left-right axis:

  - mug: the handle points along **+x**, in the x-y plane;
  - camera: the lens points along **+x** (the body's width runs along z);
  - laptop: the hinge runs along **z**; the keyboard lies in the x-z plane and extends toward +x;
    the screen stands at the back (the **-x** side) and rises in +y.

  The sign of z (which side a camera grip is on) is not pinned down by the public sources (CAMERA
  meshes are stored mirrored in z, see below); the generators put asymmetric details on +z.
* **Origin and scale.** The tight axis-aligned box is centred at 0 and its diagonal is 1, except
  for mugs: the DPDN / SPD preprocessing (whose ``label.pkl`` files AG-Pose trains and is evaluated
  on) re-centres every mug on its body axis (x = z = 0 on the axis of the cup, y at the box centre)
  and rescales it so that the box *symmetric about that origin*, ``sizes = 2 * max|p|`` per axis,
  has diagonal 1. ``mug_origin="body"`` (the default) reproduces that frame; ``mug_origin="box"``
  gives the original NOCS tight-box frame of the ``_coord.png`` maps instead.

Sources: mentian/object-deformnet ``preprocess/shape_data.py`` (CAMERA models are flipped in z to
reach the NOCS frame; each mug is shifted in x until its -x wall sits at minus half its z extent,
i.e. minus the body radius, so the handle is on +x, and then rescaled by ``2 * max|p|``) and
``preprocess/pose_data.py`` (the matching ``t`` and ``s`` relabel); StanfordMSL/MSL-RAPTOR's box
models of the REAL275 objects (mugs with x along the handle; laptops with their width along z and
the top of the screen at the smallest x); GPV-Pose ``get_sym_info`` (y up and x through the
handle; laptops mirror-symmetric in the x-y plane); the cpas_toolbox NOCS loader (NOCS x is
ShapeNetCore v2's -z, i.e. its front); the ShapeNetCore v1 README; hughw19/NOCS_CVPR2019#33 (the z
flip of the CAMERA meshes).

Mesh conventions
----------------
``vertices`` (V, 3) float64 in the canonical frame above; ``triangles`` (T, 3) int32, wound
counter-clockwise seen from outside (outward normals) for the revolved, boxed and swept parts;
``part_ids`` (T,) uint8 index into ``part_names``; ``part_colors`` (P, 3) float32 sRGB in [0, 1].
Bottle, bowl and can are built only from surfaces of revolution about y with ``segments`` (a
multiple of 4) samples per ring, so their vertex sets map onto themselves under a rotation of
``2 pi / segments`` about y; colour and texture may still break the symmetry, as on real objects.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from mempose.conventions import NOCS_CATEGORIES, NOCS_CLASS_IDS, SYMMETRIC_CATEGORIES

__all__ = [
    "CATEGORIES",
    "CATEGORY_TO_CLASS_ID",
    "SYMMETRIC_CATEGORIES",
    "PART_NAMES",
    "GENERATOR_VERSION",
    "DEFAULT_SEGMENTS",
    "MUG_ORIGINS",
    "ShapeInstance",
    "instance_seed",
    "instance_name",
    "split_instance_seeds",
    "make_instance",
    "revolve_profile",
    "box_mesh",
    "sweep_tube",
    "normalize_to_nocs",
]

#: The NOCS categories in their class-id order (class_id = index + 1), and the ones whose geometry is
#: rotation-symmetric about y (SYMMETRIC_CATEGORIES, re-exported): both from mempose.conventions.
CATEGORIES: tuple[str, ...] = NOCS_CATEGORIES
CATEGORY_TO_CLASS_ID: dict[str, int] = NOCS_CLASS_IDS
#: Part names per category; ``part_ids`` index into these.
PART_NAMES: dict[str, tuple[str, ...]] = {
    "bottle": ("body", "label", "cap"),
    "bowl": ("outer", "inner"),
    "camera": ("body", "lens", "glass", "accessory"),
    "can": ("label", "metal"),
    "laptop": ("base", "keyboard", "lid", "display"),
    "mug": ("body", "handle"),
}
#: Bumped whenever a generator changes its output for a given seed.
GENERATOR_VERSION = "1"

MUG_ORIGINS = ("body", "box")
DEFAULT_SEGMENTS = 64


@dataclass(frozen=True)
class ShapeInstance:
    """One procedural object in the NOCS canonical frame (see the module docstring).

    Attributes:
        category: one of :data:`CATEGORIES`.
        seed: the instance seed (:func:`instance_seed`).
        name: model name as written to ``model_list`` / ``_meta.txt``, e.g. ``synth_mug_0007``.
        vertices: (V, 3) float64 canonical coordinates.
        triangles: (T, 3) int32 vertex indices.
        part_ids: (T,) uint8 index into ``part_names``.
        part_names: the category's part names.
        part_colors: (P, 3) float32 sRGB base colour per part, in [0, 1].
        sizes: (3,) float64 NOCS box extents (tight box, or ``2 * max|p|`` for body-centred mugs);
            ``norm(sizes) == 1``.
        params: generator parameters (floats / strings), for reporting.
    """

    category: str
    seed: int
    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    part_ids: np.ndarray
    part_names: tuple[str, ...]
    part_colors: np.ndarray
    sizes: np.ndarray
    params: dict[str, object] = field(default_factory=dict)

    @property
    def class_id(self) -> int:
        """NOCS class id (1-indexed)."""
        return CATEGORY_TO_CLASS_ID[self.category]

    @property
    def triangle_colors(self) -> np.ndarray:
        """(T, 3) float32 per-triangle base colour."""
        return self.part_colors[self.part_ids]

    def part_mask(self, part: str) -> np.ndarray:
        """(T,) bool: triangles belonging to ``part``."""
        return self.part_ids == self.part_names.index(part)


# --------------------------------------------------------------------------------------------
# Seeds and names
# --------------------------------------------------------------------------------------------

def instance_seed(split: str, k: int) -> int:
    """Seed of the k-th instance (k >= 0) of a split: train -> 2k, test -> 2k + 1 (disjoint)."""
    if k < 0:
        raise ValueError(f"k must be >= 0, got {k}")
    if split == "train":
        return 2 * int(k)
    if split == "test":
        return 2 * int(k) + 1
    raise ValueError(f"split must be 'train' or 'test', got {split!r}")


def split_instance_seeds(split: str, count: int) -> list[int]:
    """The first ``count`` instance seeds of a split."""
    return [instance_seed(split, k) for k in range(count)]


def instance_name(category: str, seed: int) -> str:
    """Model name of an instance, e.g. ``synth_mug_0007``."""
    return f"synth_{category}_{seed:04d}"


# --------------------------------------------------------------------------------------------
# Mesh primitives
# --------------------------------------------------------------------------------------------

def revolve_profile(profile: np.ndarray, segments: int = DEFAULT_SEGMENTS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Surface of revolution of a (radius, height) polyline about the y axis.

    Args:
        profile: (K, 2) points ``(r, y)``, r >= 0. A point with r == 0 is a pole (one vertex on the
            axis) and is allowed only first and/or last. Walk the profile with the solid on the
            left in the (r right, y up) half-plane (counter-clockwise around the solid's section)
            to get outward normals.
        segments: samples per ring, a multiple of 4 so that the rings reach +-x and +-z exactly.

    Returns:
        vertices (V, 3) float64, triangles (T, 3) int32, segment_ids (T,) int32: the index k of
        the profile segment (k -> k + 1) each triangle comes from.
    """
    profile = np.asarray(profile, dtype=np.float64)
    if profile.ndim != 2 or profile.shape[1] != 2 or len(profile) < 2:
        raise ValueError(f"profile must have shape (K >= 2, 2), got {profile.shape}")
    if segments < 4 or segments % 4:
        raise ValueError(f"segments must be a positive multiple of 4, got {segments}")
    radius, height = profile[:, 0], profile[:, 1]
    if np.any(radius < 0):
        raise ValueError("profile radii must be >= 0")
    is_pole = radius <= 1e-12
    if np.any(is_pole[1:-1]):
        raise ValueError("only the first and last profile points may lie on the axis")

    # Exact quarter angles: cos/sin of k*pi/2 are rounded so the rings are symmetric to the bit.
    theta = 2.0 * np.pi * np.arange(segments) / segments
    cos_t, sin_t = np.round(np.cos(theta), 15), np.round(np.sin(theta), 15)

    ring_start: list[int] = []
    vertices: list[np.ndarray] = []
    count = 0
    for r, y, pole in zip(radius, height, is_pole):
        ring_start.append(count)
        if pole:
            vertices.append(np.array([[0.0, y, 0.0]]))
            count += 1
        else:
            vertices.append(np.stack([r * cos_t, np.full(segments, y), r * sin_t], axis=1))
            count += segments

    j = np.arange(segments)
    j_next = (j + 1) % segments
    triangles: list[np.ndarray] = []
    segment_ids: list[np.ndarray] = []
    for k in range(len(profile) - 1):
        a0, b0 = ring_start[k], ring_start[k + 1]
        if is_pole[k] and is_pole[k + 1]:
            continue
        if is_pole[k]:
            tris = np.stack([np.full(segments, a0), b0 + j, b0 + j_next], axis=1)
        elif is_pole[k + 1]:
            tris = np.stack([a0 + j, np.full(segments, b0), a0 + j_next], axis=1)
        else:
            # Quad (a, b, c, d) = (k j, k j+1, k+1 j+1, k+1 j) split as (a, d, c) + (a, c, b).
            a, b, c, d = a0 + j, a0 + j_next, b0 + j_next, b0 + j
            tris = np.concatenate([np.stack([a, d, c], 1), np.stack([a, c, b], 1)], axis=0)
        triangles.append(tris)
        segment_ids.append(np.full(len(tris), k))
    return (
        np.concatenate(vertices, axis=0),
        np.concatenate(triangles, axis=0).astype(np.int32),
        np.concatenate(segment_ids).astype(np.int32),
    )


def box_mesh(center: Sequence[float], half_extents: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box with outward normals: 24 vertices (4 per face, flat faces), 12 triangles."""
    center = np.asarray(center, dtype=np.float64)
    half = np.asarray(half_extents, dtype=np.float64)
    corners_uv = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    vertices, triangles = [], []
    for axis in range(3):
        b, c = (axis + 1) % 3, (axis + 2) % 3  # (axis, b, c) cyclic: e_b x e_c = e_axis
        for sign in (-1.0, 1.0):
            face = np.zeros((4, 3))
            face[:, axis] = sign * half[axis]
            face[:, b] = corners_uv[:, 0] * half[b]
            face[:, c] = corners_uv[:, 1] * half[c]
            base = 4 * len(vertices)
            order = [0, 1, 2, 0, 2, 3] if sign > 0 else [0, 2, 1, 0, 3, 2]
            triangles.append(base + np.array(order).reshape(2, 3))
            vertices.append(face + center)
    return np.concatenate(vertices, 0), np.concatenate(triangles, 0).astype(np.int32)


def sweep_tube(
    centerline: np.ndarray,
    radius_in_plane: float,
    radius_out_of_plane: float,
    segments: int = 16,
    cap_ends: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Elliptical tube swept along a centreline lying in the x-y plane (z = 0).

    Args:
        centerline: (K, 3) points with z = 0.
        radius_in_plane: semi-axis of the section within the x-y plane.
        radius_out_of_plane: semi-axis of the section along z.
        segments: samples per section.
        cap_ends: close both ends with a fan.

    Returns:
        vertices (V, 3) float64, triangles (T, 3) int32 with outward normals.
    """
    centerline = np.asarray(centerline, dtype=np.float64)
    tangent = np.gradient(centerline, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    e_z = np.array([0.0, 0.0, 1.0])
    # (normal, tangent, e_z) is right-handed, so (a, d, c) + (a, c, b) faces outward (see revolve).
    normal = np.cross(tangent, e_z)
    phi = 2.0 * np.pi * np.arange(segments) / segments
    section = (radius_in_plane * np.cos(phi))[None, :, None] * normal[:, None, :] + (
        radius_out_of_plane * np.sin(phi)
    )[None, :, None] * e_z[None, None, :]
    rings = centerline[:, None, :] + section
    num = len(centerline)
    vertices = [rings.reshape(-1, 3)]
    j = np.arange(segments)
    j_next = (j + 1) % segments
    tris = []
    for k in range(num - 1):
        a, b = k * segments + j, k * segments + j_next
        c, d = (k + 1) * segments + j_next, (k + 1) * segments + j
        tris += [np.stack([a, d, c], 1), np.stack([a, c, b], 1)]
    if cap_ends:
        start_center, end_center = num * segments, num * segments + 1
        vertices.append(centerline[[0, -1]])
        # The start cap faces -tangent, the end cap +tangent.
        tris.append(np.stack([np.full(segments, start_center), j, j_next], 1))
        last = (num - 1) * segments
        tris.append(np.stack([np.full(segments, end_center), last + j_next, last + j], 1))
    return np.concatenate(vertices, 0), np.concatenate(tris, 0).astype(np.int32)


def _rotate_y_axis_to_x(vertices: np.ndarray) -> np.ndarray:
    """Proper rotation taking +y to +x (and +x to -y), so a revolved part gets its axis along x."""
    rotation = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    return vertices @ rotation.T


class _MeshBuilder:
    """Collects parts into one mesh with per-triangle part ids."""

    def __init__(self, part_names: tuple[str, ...]):
        self.part_names = part_names
        self._vertices: list[np.ndarray] = []
        self._triangles: list[np.ndarray] = []
        self._part_ids: list[np.ndarray] = []
        self._count = 0

    def add(self, vertices: np.ndarray, triangles: np.ndarray, part: str | np.ndarray) -> None:
        if isinstance(part, str):
            part_ids = np.full(len(triangles), self.part_names.index(part), dtype=np.uint8)
        else:
            part_ids = np.asarray(part, dtype=np.uint8)
        self._vertices.append(np.asarray(vertices, dtype=np.float64))
        self._triangles.append(np.asarray(triangles, dtype=np.int64) + self._count)
        self._part_ids.append(part_ids)
        self._count += len(vertices)

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return (
            np.concatenate(self._vertices, 0),
            np.concatenate(self._triangles, 0).astype(np.int32),
            np.concatenate(self._part_ids, 0),
        )


def normalize_to_nocs(vertices: np.ndarray, origin: str = "box") -> tuple[np.ndarray, np.ndarray]:
    """Move and scale vertices into the NOCS frame.

    Args:
        vertices: (V, 3) in any unit, already oriented (y up, front +x).
        origin: ``"box"``: centre the tight box at 0 and give it diagonal 1; ``sizes`` are the
            tight extents. ``"axis"``: keep x = z = 0 where the generator put the object's axis
            (the DPDN / SPD mug frame), centre only y on the tight box, and scale so the box
            symmetric about the origin, ``sizes = 2 * max|p|``, has diagonal 1.

    Returns:
        vertices (V, 3) float64 and sizes (3,) float64 with ``norm(sizes) == 1``.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    lo, hi = vertices.min(0), vertices.max(0)
    if origin == "box":
        centered = vertices - (lo + hi) / 2.0
        sizes = hi - lo
    elif origin == "axis":
        centered = vertices - np.array([0.0, (lo[1] + hi[1]) / 2.0, 0.0])
        sizes = 2.0 * np.abs(centered).max(0)
    else:
        raise ValueError(f"origin must be 'box' or 'axis', got {origin!r}")
    scale = 1.0 / np.linalg.norm(sizes)
    return centered * scale, sizes * scale


# --------------------------------------------------------------------------------------------
# Colours
# --------------------------------------------------------------------------------------------

def _hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    i = int(h * 6.0) % 6
    f = h * 6.0 - np.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i], dtype=np.float32)


def _random_color(rng: np.random.Generator, sat=(0.3, 0.9), val=(0.35, 0.95)) -> np.ndarray:
    return _hsv_to_rgb(rng.uniform(), rng.uniform(*sat), rng.uniform(*val))


def _dark_color(rng: np.random.Generator) -> np.ndarray:
    return np.full(3, rng.uniform(0.03, 0.15), dtype=np.float32) + rng.uniform(-0.02, 0.02, 3).astype(np.float32)


def _neutral_color(rng: np.random.Generator) -> np.ndarray:
    """Black, greys, silver or white, slightly tinted: camera bodies, laptops, metal."""
    level = rng.choice([rng.uniform(0.05, 0.2), rng.uniform(0.3, 0.6), rng.uniform(0.65, 0.9)])
    return np.clip(np.full(3, level) + rng.uniform(-0.03, 0.03, 3), 0, 1).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Category generators. Each returns (vertices, triangles, part_ids, part_colors, params) in an
# arbitrary unit, standing on y = 0 (or centred), front +x; make_instance normalises.
# --------------------------------------------------------------------------------------------

def _smooth_ramp(count: int) -> np.ndarray:
    """(count,) samples of [0, 1] (inclusive)."""
    return np.linspace(0.0, 1.0, count)


def _bottle(rng: np.random.Generator, segments: int):
    height = 1.0
    body_radius = rng.uniform(0.12, 0.21)
    bottom_radius = body_radius * rng.uniform(0.9, 1.0)
    body_top = rng.uniform(0.42, 0.68) * height
    shoulder_len = rng.uniform(0.07, 0.2) * height
    neck_radius = max(body_radius * rng.uniform(0.22, 0.5), 0.035)
    cap_height = rng.uniform(0.04, 0.09) * height
    cap_radius = neck_radius * rng.uniform(1.0, 1.18)
    shoulder_kind = rng.choice(["round", "cone", "ogive"])
    waist = rng.uniform(0.86, 1.0) if rng.uniform() < 0.35 else 1.0
    waist_at = rng.uniform(0.3, 0.7) * body_top
    chamfer = rng.uniform(0.01, 0.025)
    neck_top = height - cap_height

    points: list[tuple[float, float]] = [(0.0, 0.012), (bottom_radius - chamfer, 0.0), (bottom_radius, chamfer)]
    # Body wall with an optional waist (water bottles); the radius eases from bottom to body.
    for t in _smooth_ramp(9)[1:]:
        y = chamfer + t * (body_top - chamfer)
        r = bottom_radius + (body_radius - bottom_radius) * t
        r *= 1.0 - (1.0 - waist) * np.exp(-(((y - waist_at) / (0.12 * height)) ** 2))
        points.append((r, y))
    shoulder_top = body_top + shoulder_len
    for t in _smooth_ramp(10)[1:]:
        if shoulder_kind == "round":
            # Quarter ellipse from the body wall to the neck.
            r = neck_radius + (body_radius - neck_radius) * np.cos(t * np.pi / 2.0)
            y = body_top + shoulder_len * np.sin(t * np.pi / 2.0)
        elif shoulder_kind == "cone":
            r = body_radius + (neck_radius - body_radius) * t
            y = body_top + shoulder_len * t
        else:  # ogive: stays wide, then pulls in
            r = neck_radius + (body_radius - neck_radius) * (1.0 - t**2)
            y = body_top + shoulder_len * t
        points.append((r, y))
    points.append((neck_radius, max(neck_top, shoulder_top + 0.02)))
    neck_top = points[-1][1]
    # Cap: a slightly wider cylinder with a rounded top edge, closed on the axis.
    points += [(cap_radius, neck_top), (cap_radius, height - 0.01), (cap_radius - 0.01, height), (0.0, height)]
    profile = np.array(points)
    vertices, triangles, seg = revolve_profile(profile, segments)

    # Parts by profile segment: cap above the neck, label band on the body.
    seg_y = (profile[seg, 1] + profile[seg + 1, 1]) / 2.0
    part_ids = np.zeros(len(triangles), dtype=np.uint8)
    has_label = rng.uniform() < 0.75
    label_lo = rng.uniform(0.12, 0.3) * body_top
    label_hi = rng.uniform(0.6, 0.95) * body_top
    if has_label:
        part_ids[(seg_y > label_lo) & (seg_y < label_hi)] = 1
    part_ids[seg_y >= neck_top - 1e-9] = 2
    glass = rng.uniform() < 0.4
    body_color = (
        _hsv_to_rgb(rng.choice([0.3, 0.08, 0.55]) + rng.uniform(-0.04, 0.04), rng.uniform(0.3, 0.8), rng.uniform(0.15, 0.5))
        if glass
        else _random_color(rng)
    )
    colors = np.stack([body_color, _random_color(rng, val=(0.6, 1.0)), _random_color(rng)])
    params = dict(body_radius=body_radius, body_top=body_top, shoulder=str(shoulder_kind), neck_radius=neck_radius,
                  cap_height=cap_height, waist=waist, has_label=bool(has_label))
    return vertices, triangles, part_ids, colors, params


def _bowl(rng: np.random.Generator, segments: int):
    rim_radius = 1.0
    depth = rng.uniform(0.3, 0.65) * rim_radius
    foot_radius = rng.uniform(0.32, 0.58) * rim_radius
    foot_height = rng.uniform(0.0, 0.06) * rim_radius
    thickness = rng.uniform(0.025, 0.06) * rim_radius
    bottom_thickness = thickness * rng.uniform(1.0, 1.8)
    power = rng.uniform(1.3, 3.0)
    height = foot_height + depth

    def outer(eta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # Rounded wall: spreads fast at the bottom, ends vertical at the rim.
        return foot_radius + (rim_radius - foot_radius) * (1.0 - (1.0 - eta) ** power), foot_height + depth * eta

    points: list[tuple[float, float]] = []
    if foot_height > 0.01:
        foot_width = min(0.08, 0.3 * foot_radius)
        points += [(0.0, foot_height * 0.4), (foot_radius - foot_width, foot_height * 0.4),
                   (foot_radius - foot_width, 0.0), (foot_radius, 0.0)]
    else:
        points += [(0.0, 0.0)]
    eta = _smooth_ramp(14)
    r_out, y_out = outer(eta)
    points += list(zip(r_out, y_out))
    points.append((rim_radius - thickness / 2.0, height + thickness * 0.35))  # rounded lip
    # Inner wall: the outer wall offset inward, down to the inner bottom.
    inner_bottom = foot_height + bottom_thickness
    for e in eta[::-1]:
        r, y = outer(np.array(e))
        r, y = float(r) - thickness, float(y)
        if y <= inner_bottom + 1e-3 or r <= thickness:
            break
        points.append((r, y))
    last_r = points[-1][0]
    points += [(max(last_r - thickness, 0.5 * last_r), inner_bottom), (0.0, inner_bottom)]
    profile = np.array(points)
    vertices, triangles, seg = revolve_profile(profile, segments)
    lip_index = 1 + int(np.argmax(profile[1:, 1]))  # the lip point: the inner surface starts there
    part_ids = (seg >= lip_index).astype(np.uint8)
    outer_color = _random_color(rng, sat=(0.0, 0.8), val=(0.4, 0.97))
    inner_color = outer_color if rng.uniform() < 0.6 else _random_color(rng, sat=(0.0, 0.4), val=(0.7, 0.97))
    params = dict(depth=depth, foot_radius=foot_radius, foot_height=foot_height, thickness=thickness, power=power)
    return vertices, triangles, part_ids, np.stack([outer_color, inner_color]), params


def _can(rng: np.random.Generator, segments: int):
    height = 1.0
    radius = rng.uniform(0.25, 0.6) * height
    chamfer = rng.uniform(0.015, 0.035)
    neck_height = rng.uniform(0.0, 0.08) * height
    neck_in = rng.uniform(0.0, 0.12) * radius if neck_height > 0.01 else 0.0
    lip_height = rng.uniform(0.008, 0.02)
    lip_width = rng.uniform(0.015, 0.035)
    recess = rng.uniform(0.01, 0.03)
    dome = rng.uniform(0.01, 0.04)
    top_radius = radius - neck_in
    points = [
        (0.0, dome), (0.85 * radius, 0.0), (radius - chamfer, 0.0), (radius, chamfer),
        (radius, height - neck_height - lip_height),
    ]
    if neck_height > 0.01:
        points.append((top_radius, height - lip_height))
    points += [
        (top_radius, height), (top_radius - lip_width, height),
        (top_radius - lip_width, height - recess), (0.0, height - recess),
    ]
    profile = np.array(points)
    vertices, triangles, seg = revolve_profile(profile, segments)
    wall_segment = 3  # (radius, chamfer) -> (radius, top of wall): the printed label
    part_ids = np.where(seg == wall_segment, 0, 1).astype(np.uint8)
    colors = np.stack([_random_color(rng), _neutral_color(rng)])
    params = dict(radius=radius, neck_height=neck_height, neck_in=neck_in, recess=recess)
    return vertices, triangles, part_ids, colors, params


def _mug(rng: np.random.Generator, segments: int):
    height = 1.0
    bottom_radius = rng.uniform(0.32, 0.5) * height
    top_radius = bottom_radius * rng.uniform(0.95, 1.22)
    wall = rng.uniform(0.03, 0.06) * height
    base = rng.uniform(0.04, 0.09) * height
    fillet = rng.uniform(0.01, 0.04)

    def outer_radius(y: float) -> float:
        return bottom_radius + (top_radius - bottom_radius) * y / height

    points = [(0.0, 0.006), (bottom_radius - fillet, 0.0), (bottom_radius, fillet), (top_radius, height),
              (top_radius - wall / 2.0, height + wall * 0.3), (top_radius - wall, height),
              (bottom_radius - wall + (top_radius - bottom_radius) * base / height, base), (0.0, base)]
    body_v, body_t, _ = revolve_profile(np.array(points), segments)

    # Handle: a super-elliptical arc in the x-y plane on the +x side (the NOCS handle direction),
    # its ends sunk half a wall deep into the body so no seam shows.
    y_top = rng.uniform(0.68, 0.86) * height
    y_bottom = rng.uniform(0.14, 0.4) * height
    reach = rng.uniform(0.18, 0.38) * height
    tube_r = rng.uniform(0.028, 0.05) * height
    tube_z = tube_r * rng.uniform(1.0, 1.8)
    squareness = rng.uniform(0.45, 1.0)
    y_top = min(y_top, height - tube_r - 0.03)
    theta = np.linspace(-np.pi / 2.0, np.pi / 2.0, 33)[::-1]  # top -> bottom
    y_mid, half_span = (y_top + y_bottom) / 2.0, (y_top - y_bottom) / 2.0
    cos_t, sin_t = np.cos(theta), np.sin(theta)
    shaped_cos = np.sign(cos_t) * np.abs(cos_t) ** squareness
    shaped_sin = np.sign(sin_t) * np.abs(sin_t) ** squareness
    y = y_mid + half_span * shaped_sin
    anchor_x = np.array([outer_radius(v) for v in y]) - wall / 2.0
    x = anchor_x + (reach + wall / 2.0) * shaped_cos
    centerline = np.stack([x, y, np.zeros_like(x)], axis=1)
    handle_v, handle_t = sweep_tube(centerline, tube_r, tube_z, segments=16)

    builder = _MeshBuilder(PART_NAMES["mug"])
    builder.add(body_v, body_t, "body")
    builder.add(handle_v, handle_t, "handle")
    vertices, triangles, part_ids = builder.build()
    body_color = _random_color(rng, sat=(0.0, 0.9), val=(0.35, 0.97))
    handle_color = body_color if rng.uniform() < 0.8 else _random_color(rng)
    params = dict(bottom_radius=bottom_radius, top_radius=top_radius, wall=wall, reach=reach,
                  handle_top=y_top, handle_bottom=y_bottom, tube_radius=tube_r, squareness=squareness)
    return vertices, triangles, part_ids, np.stack([body_color, handle_color]), params


def _camera(rng: np.random.Generator, segments: int):
    kind = str(rng.choice(["compact", "mirrorless", "dslr"]))
    width = 1.0  # along z (left-right)
    body_h = rng.uniform(0.55, 0.78) * width
    body_d = rng.uniform(0.22, 0.42 if kind != "compact" else 0.3) * width  # along x (front-back)
    builder = _MeshBuilder(PART_NAMES["camera"])
    v, t = box_mesh([0.0, body_h / 2.0, 0.0], [body_d / 2.0, body_h / 2.0, width / 2.0])
    builder.add(v, t, "body")

    # Lens along +x, out of the front face x = body_d / 2.
    if kind == "compact":
        lens_r = rng.uniform(0.14, 0.24) * body_h
        lens_len = rng.uniform(0.1, 0.45) * width
        lens_z = rng.uniform(-0.22, 0.0) * width  # compacts often carry the lens off-centre
    else:
        lens_r = rng.uniform(0.3, 0.42) * body_h
        lens_len = rng.uniform(0.3, 0.95) * width if kind == "dslr" else rng.uniform(0.2, 0.6) * width
        lens_z = rng.uniform(-0.06, 0.06) * width
    lens_y = body_h * rng.uniform(0.42, 0.5)
    ring_r = lens_r * rng.uniform(0.88, 1.12)
    step_at = lens_len * rng.uniform(0.3, 0.7)
    glass_r = min(lens_r, ring_r) * rng.uniform(0.7, 0.88)
    recess = min(0.04, 0.2 * lens_len)
    lens_profile = np.array([
        (0.0, 0.0), (lens_r, 0.0), (lens_r, step_at), (ring_r, step_at), (ring_r, lens_len),
        (glass_r, lens_len), (glass_r, lens_len - recess), (0.0, lens_len - recess),
    ])
    lv, lt, lseg = revolve_profile(lens_profile, 32)
    lv = _rotate_y_axis_to_x(lv) + np.array([body_d / 2.0 - 0.01, lens_y, lens_z])
    lens_part = PART_NAMES["camera"].index("lens")
    glass_part = PART_NAMES["camera"].index("glass")
    builder.add(lv, lt, np.where(lseg == len(lens_profile) - 2, glass_part, lens_part))

    extras = []
    if kind == "dslr":
        # Pentaprism hump on top and a grip on the +z side of the front.
        hump_w, hump_h = rng.uniform(0.25, 0.4) * width, rng.uniform(0.12, 0.22) * body_h
        extras.append(box_mesh([0.0, body_h + hump_h / 2.0 - 0.005, lens_z], [body_d * 0.4, hump_h / 2.0, hump_w / 2.0]))
    # The grip stays clear of the lens barrel.
    grip_w = min(rng.uniform(0.14, 0.24) * width, width / 2.0 - (lens_z + max(lens_r, ring_r)) - 0.02)
    grip_d = rng.uniform(0.08, 0.2) * width
    if (kind != "compact" or rng.uniform() < 0.5) and grip_w > 0.06:
        extras.append(box_mesh([body_d / 2.0 + grip_d / 2.0 - 0.005, body_h * 0.45, width / 2.0 - grip_w / 2.0],
                               [grip_d / 2.0, body_h * 0.43, grip_w / 2.0]))
    if kind == "compact" or rng.uniform() < 0.3:
        flash_w = rng.uniform(0.12, 0.25) * width
        extras.append(box_mesh([body_d * 0.2, body_h + 0.03, -width / 2.0 + flash_w / 2.0 + 0.05],
                               [body_d * 0.25, 0.035, flash_w / 2.0]))
    # Shutter button: a short cylinder standing on the top, on the grip side.
    button_v, button_t, _ = revolve_profile(np.array([(0.0, 0.0), (0.035, 0.0), (0.035, 0.04), (0.0, 0.04)]), 16)
    extras.append((button_v + np.array([body_d * 0.1, body_h - 0.005, width * 0.32]), button_t))
    for v, t in extras:
        builder.add(v, t, "accessory")
    vertices, triangles, part_ids = builder.build()
    body_color = _neutral_color(rng) if rng.uniform() < 0.8 else _random_color(rng)
    colors = np.stack([body_color, _dark_color(rng), _hsv_to_rgb(0.6, 0.5, 0.08),
                       body_color if rng.uniform() < 0.5 else _dark_color(rng)])
    params = dict(kind=kind, body_height=body_h, body_depth=body_d, lens_radius=lens_r, lens_length=lens_len,
                  lens_z=lens_z)
    return vertices, triangles, part_ids, colors, params


def _laptop(rng: np.random.Generator, segments: int):
    width = 1.0  # along z, the hinge axis
    depth = rng.uniform(0.62, 0.76) * width  # base, along x (front = +x)
    base_t = rng.uniform(0.03, 0.07) * width
    lid_t = rng.uniform(0.012, 0.03) * width
    lid_len = depth * rng.uniform(0.9, 1.0)
    opening_deg = rng.uniform(70.0, 135.0)
    alpha = np.deg2rad(opening_deg)
    builder = _MeshBuilder(PART_NAMES["laptop"])
    v, t = box_mesh([0.0, base_t / 2.0, 0.0], [depth / 2.0, base_t / 2.0, width / 2.0])
    builder.add(v, t, "base")
    # Keyboard and trackpad: slightly raised plates (no coplanar faces for the ray caster).
    plate = 0.002 * width
    kb_depth = depth * rng.uniform(0.35, 0.45)
    kb_x = -depth / 2.0 + depth * 0.08 + kb_depth / 2.0
    v, t = box_mesh([kb_x, base_t + plate / 2.0, 0.0], [kb_depth / 2.0, plate / 2.0, width * rng.uniform(0.4, 0.46)])
    builder.add(v, t, "keyboard")
    pad_x = kb_x + kb_depth / 2.0 + depth * 0.2
    v, t = box_mesh([min(pad_x, depth / 2.0 - depth * 0.14), base_t + plate / 2.0, 0.0],
                    [depth * 0.1, plate / 2.0, width * rng.uniform(0.12, 0.2)])
    builder.add(v, t, "keyboard")

    # Lid: a slab hinged on the back top edge of the base (x = -depth/2, y = base_t), rotated by
    # the opening angle about z. Closed (alpha = 0) it would lie on the base with the display face
    # down; open at 90 deg it stands upright behind the base with the display facing +x.
    hinge = np.array([-depth / 2.0, base_t, 0.0])
    rot = np.array([[np.cos(alpha), -np.sin(alpha), 0.0], [np.sin(alpha), np.cos(alpha), 0.0], [0.0, 0.0, 1.0]])
    v, t = box_mesh([lid_len / 2.0, lid_t / 2.0, 0.0], [lid_len / 2.0, lid_t / 2.0, width / 2.0])
    builder.add(v @ rot.T + hinge, t, "lid")
    margin = lid_len * rng.uniform(0.04, 0.08)
    v, t = box_mesh([lid_len / 2.0, -plate / 2.0, 0.0], [lid_len / 2.0 - margin, plate / 2.0, width / 2.0 - margin])
    builder.add(v @ rot.T + hinge, t, "display")
    vertices, triangles, part_ids = builder.build()
    shell = _neutral_color(rng) if rng.uniform() < 0.85 else _random_color(rng, sat=(0.2, 0.6))
    colors = np.stack([shell, _dark_color(rng), shell, _hsv_to_rgb(0.6, rng.uniform(0.2, 0.6), rng.uniform(0.03, 0.12))])
    params = dict(opening_deg=float(opening_deg), base_depth=depth, base_thickness=base_t, lid_thickness=lid_t,
                  lid_length=lid_len)
    return vertices, triangles, part_ids, colors, params


_GENERATORS = {
    "bottle": _bottle,
    "bowl": _bowl,
    "camera": _camera,
    "can": _can,
    "laptop": _laptop,
    "mug": _mug,
}


@lru_cache(maxsize=512)
def make_instance(category: str, seed: int, mug_origin: str = "body", segments: int = DEFAULT_SEGMENTS) -> ShapeInstance:
    """Build instance ``seed`` of ``category`` in the NOCS frame (cached; arrays are read-only).

    Args:
        category: one of :data:`CATEGORIES`.
        seed: instance seed; see :func:`instance_seed` for the split convention.
        mug_origin: ``"body"`` (DPDN / SPD label frame, default) or ``"box"`` (tight box); ignored
            for other categories.
        segments: ring samples of the revolved parts (multiple of 4).
    """
    if category not in _GENERATORS:
        raise ValueError(f"unknown category {category!r}; expected one of {CATEGORIES}")
    if mug_origin not in MUG_ORIGINS:
        raise ValueError(f"mug_origin must be one of {MUG_ORIGINS}, got {mug_origin!r}")
    # The category index is mixed into the stream so seed 7 of two categories is unrelated.
    rng = np.random.default_rng([CATEGORIES.index(category), int(seed), 0x5EED])
    vertices, triangles, part_ids, colors, params = _GENERATORS[category](rng, segments)
    origin = "axis" if (category == "mug" and mug_origin == "body") else "box"
    vertices, sizes = normalize_to_nocs(vertices, origin)
    part_ids = part_ids.astype(np.uint8)
    colors = np.clip(colors, 0.0, 1.0).astype(np.float32)
    for array in (vertices, triangles, part_ids, colors, sizes):
        array.setflags(write=False)
    return ShapeInstance(
        category=category,
        seed=int(seed),
        name=instance_name(category, int(seed)),
        vertices=vertices,
        triangles=triangles,
        part_ids=part_ids,
        part_names=PART_NAMES[category],
        part_colors=colors,
        sizes=sizes,
        params={k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in params.items()},
    )
