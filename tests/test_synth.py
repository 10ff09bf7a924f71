"""mempose-synth: canonical conventions of the procedural shapes, the renderer against known answers
and naive twins, the NOCS file layout read back with cv2, determinism and the CLI."""

import json
import math
import pickle
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
from fsguard import assert_unchanged, snapshot

from mempose.data import shapes as S
from mempose.data import synth

SEEDS = range(8)


# --------------------------------------------------------------------------------------------
# Naive twins
# --------------------------------------------------------------------------------------------

def revolve_naive(profile, segments):
    """Loop-by-loop twin of shapes.revolve_profile."""
    vertices, starts = [], []
    for r, y in profile:
        starts.append(len(vertices))
        if r <= 1e-12:
            vertices.append((0.0, y, 0.0))
        else:
            for j in range(segments):
                theta = 2.0 * math.pi * j / segments
                vertices.append((r * round(math.cos(theta), 15), y, r * round(math.sin(theta), 15)))
    triangles, seg_ids = [], []
    for k in range(len(profile) - 1):
        pole_a, pole_b = profile[k][0] <= 1e-12, profile[k + 1][0] <= 1e-12
        if pole_a and pole_b:
            continue
        firsts, seconds = [], []
        for j in range(segments):
            jn = (j + 1) % segments
            if pole_a:
                firsts.append((starts[k], starts[k + 1] + j, starts[k + 1] + jn))
            elif pole_b:
                firsts.append((starts[k] + j, starts[k + 1], starts[k] + jn))
            else:
                a, b = starts[k] + j, starts[k] + jn
                c, d = starts[k + 1] + jn, starts[k + 1] + j
                firsts.append((a, d, c))
                seconds.append((a, c, b))
        for tri in firsts + seconds:
            triangles.append(tri)
            seg_ids.append(k)
    return np.array(vertices), np.array(triangles), np.array(seg_ids)


def bbox_naive(mask_bool):
    rows = [r for r in range(mask_bool.shape[0]) if mask_bool[r].any()]
    cols = [c for c in range(mask_bool.shape[1]) if mask_bool[:, c].any()]
    return [rows[0], cols[0], rows[-1] + 1, cols[-1] + 1]


def backproject_naive(pixels, depth_m, intr):
    """Loop over (row, col) pixels: x = (u - cx) z / fx, y = (v - cy) z / fy."""
    fx, fy, cx, cy = intr.fx, intr.fy, intr.cx, intr.cy
    out = []
    for (v, u), z in zip(pixels, depth_m):
        out.append(((u - cx) * z / fx, (v - cy) * z / fy, z))
    return np.array(out)


def decode_coord_png(path):
    """The reader convention of docs/data_formats.md."""
    c = cv2.imread(str(path))[:, :, (2, 1, 0)].astype(np.float64) / 255.0
    c[:, :, 2] = 1.0 - c[:, :, 2]
    return c - 0.5


def depth_jumps_naive(depth, missing=10.0):
    h, w = depth.shape
    out = np.zeros((h, w))
    for r in range(h):
        for c in range(w):
            z = depth[r, c] if depth[r, c] > 0 else missing
            best = 0.0
            if c > 0:
                zl = depth[r, c - 1] if depth[r, c - 1] > 0 else missing
                best = max(best, abs(z - zl))
            if r > 0:
                zu = depth[r - 1, c] if depth[r - 1, c] > 0 else missing
                best = max(best, abs(z - zu))
            out[r, c] = best
    return out


def edge_counts(triangles):
    edges = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return counts


def consistently_oriented(triangles):
    """Closed and consistently wound: every directed edge occurs once, and so does its reverse."""
    directed = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    unique, counts = np.unique(directed, axis=0, return_counts=True)
    forward = {tuple(e) for e in unique}
    return bool(np.all(counts == 1) and all((b, a) in forward for a, b in forward))


def signed_volume(vertices, triangles):
    p0, p1, p2 = (vertices[triangles[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", p0, np.cross(p1, p2)).sum() / 6.0)


def part_vertices(inst, part):
    return inst.vertices[np.unique(inst.triangles[inst.part_mask(part)])]


def ray_down_first_hit_y(inst, x=0.0, z=0.0):
    """y of the first surface hit by a ray going straight down through (x, z) from above."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(inst.vertices.astype(np.float32)), o3d.core.Tensor(inst.triangles.astype(np.uint32)))
    ray = o3d.core.Tensor(np.array([[x, 2.0, z, 0.0, -1.0, 0.0]], np.float32))
    return 2.0 - float(scene.cast_rays(ray)["t_hit"].numpy()[0])


# --------------------------------------------------------------------------------------------
# Mesh primitives
# --------------------------------------------------------------------------------------------

def test_revolve_matches_naive_twin():
    profile = np.array([(0.0, 0.0), (0.4, 0.0), (0.5, 0.3), (0.3, 0.9), (0.0, 1.0)])
    v, t, seg = S.revolve_profile(profile, 12)
    v_ref, t_ref, seg_ref = revolve_naive(profile, 12)
    np.testing.assert_allclose(v, v_ref, atol=1e-15)
    np.testing.assert_array_equal(t, t_ref)
    np.testing.assert_array_equal(seg, seg_ref)
    # Open profile (no poles): a tube.
    tube = np.array([(0.5, 0.0), (0.5, 1.0)])
    v, t, _ = S.revolve_profile(tube, 8)
    v_ref, t_ref, _ = revolve_naive(tube, 8)
    np.testing.assert_array_equal(t, t_ref)
    assert v.shape == (16, 3)


def test_revolve_closed_profile_is_watertight_and_outward():
    profile = np.array([(0.0, 0.0), (1.0, 0.0), (1.0, 2.0), (0.0, 2.0)])
    v, t, _ = S.revolve_profile(profile, 64)
    assert consistently_oriented(t)
    # A 64-gon prism of circumradius 1 and height 2: volume 2 * (64/2) sin(2 pi / 64).
    assert signed_volume(v, t) == pytest.approx(2.0 * 32 * math.sin(2 * math.pi / 64), rel=1e-12)


def test_revolve_rejects_bad_input():
    with pytest.raises(ValueError):
        S.revolve_profile(np.array([(0.0, 0.0), (0.0, 1.0), (1.0, 1.0), (0.0, 2.0)]), 8)  # inner pole
    with pytest.raises(ValueError):
        S.revolve_profile(np.array([(0.0, 0.0), (1.0, 1.0)]), 6)  # not a multiple of 4


def test_box_mesh_known_answer():
    v, t = S.box_mesh([1.0, 2.0, 3.0], [0.5, 1.0, 1.5])
    assert signed_volume(v, t) == pytest.approx(1.0 * 2.0 * 3.0)
    corners = {tuple(p) for p in np.round(v, 12)}
    assert corners == {(1 + sx * 0.5, 2 + sy * 1.0, 3 + sz * 1.5) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)}
    # Every face normal points away from the centre.
    p0, p1, p2 = (v[t[:, i]] for i in range(3))
    normals = np.cross(p1 - p0, p2 - p0)
    assert np.all(np.einsum("ij,ij->i", normals, (p0 + p1 + p2) / 3 - [1, 2, 3]) > 0)


def test_sweep_tube_closed_and_outward():
    theta = np.linspace(0.0, np.pi, 20)
    line = np.stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)], 1)
    v, t = S.sweep_tube(line, 0.1, 0.15, segments=12)
    assert consistently_oriented(t)
    # Half an elliptic torus: (12-gon area 3 a b) * (centreline length ~ pi R), to ~1 %.
    assert signed_volume(v, t) == pytest.approx(3 * 0.1 * 0.15 * math.pi, rel=0.02)
    # A straight tube is an exact prism.
    straight = np.stack([np.linspace(0.0, 2.0, 5), np.zeros(5), np.zeros(5)], 1)
    v, t = S.sweep_tube(straight, 0.1, 0.15, segments=12)
    assert consistently_oriented(t)
    assert signed_volume(v, t) == pytest.approx(3 * 0.1 * 0.15 * 2.0, rel=1e-12)


# --------------------------------------------------------------------------------------------
# Canonical conventions of the instances
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("category", [c for c in S.CATEGORIES if c != "mug"])
def test_tight_box_centred_unit_diagonal(category):
    for seed in SEEDS:
        inst = S.make_instance(category, seed)
        lo, hi = inst.vertices.min(0), inst.vertices.max(0)
        np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-12)
        assert np.linalg.norm(hi - lo) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(inst.sizes, hi - lo, atol=1e-12)
        assert signed_volume(inst.vertices, inst.triangles) > 0  # outward normals


def test_mug_frames():
    for seed in SEEDS:
        body = S.make_instance("mug", seed)  # DPDN / SPD label frame
        box = S.make_instance("mug", seed, mug_origin="box")
        v = body.vertices
        np.testing.assert_allclose(body.sizes, 2 * np.abs(v).max(0), atol=1e-12)
        assert np.linalg.norm(body.sizes) == pytest.approx(1.0, abs=1e-12)
        # The body part is a surface of revolution centred on the y axis.
        cup = part_vertices(body, "body")
        np.testing.assert_allclose(cup[:, [0, 2]].max(0), -cup[:, [0, 2]].min(0), atol=1e-12)
        lo, hi = v.min(0), v.max(0)
        assert (lo[1] + hi[1]) / 2 == pytest.approx(0.0, abs=1e-12)
        assert (lo[2] + hi[2]) / 2 == pytest.approx(0.0, abs=1e-12)
        assert hi[0] > -lo[0]  # the tight box is off-centre toward the handle
        # The tight-box variant is the same shape, recentred and rescaled.
        lo_b, hi_b = box.vertices.min(0), box.vertices.max(0)
        np.testing.assert_allclose((lo_b + hi_b) / 2, 0.0, atol=1e-12)
        assert np.linalg.norm(hi_b - lo_b) == pytest.approx(1.0, abs=1e-12)
        ratio = (hi_b - lo_b) / (hi - lo)
        np.testing.assert_allclose(ratio, ratio[0], rtol=1e-9)


@pytest.mark.parametrize("category", S.SYMMETRIC_CATEGORIES)
def test_symmetric_categories_are_rotation_symmetric(category):
    for seed in SEEDS:
        inst = S.make_instance(category, seed)
        v = inst.vertices
        step = 2 * math.pi / S.DEFAULT_SEGMENTS
        rot = np.array([[math.cos(step), 0, math.sin(step)], [0, 1, 0], [-math.sin(step), 0, math.cos(step)]])
        rotated = v @ rot.T
        # Every rotated vertex lands on a vertex (nearest-neighbour distance ~ 0).
        d2 = ((rotated[:, None, :] - v[None, :, :]) ** 2).sum(-1).min(1)
        assert np.sqrt(d2.max()) < 1e-9
        # Circular in plan: equal x and z extents, and the rings are true circles.
        assert inst.sizes[0] == pytest.approx(inst.sizes[2], abs=1e-12)
        # Every vertex belongs to a full ring (same height and radius, all segments) or is a pole.
        rings = np.stack([np.round(v[:, 1], 9), np.round(np.hypot(v[:, 0], v[:, 2]), 9)], 1)
        _, counts = np.unique(rings, axis=0, return_counts=True)
        assert set(counts.tolist()) <= {1, S.DEFAULT_SEGMENTS}


def test_mug_handle_points_along_plus_x():
    for seed in SEEDS:
        inst = S.make_instance("mug", seed)
        handle, cup = part_vertices(inst, "handle"), part_vertices(inst, "body")
        centroid = handle.mean(0)
        assert centroid[0] > cup[:, 0].max() * 0.8
        assert abs(centroid[2]) < 1e-6  # in the x-y plane
        assert handle[:, 0].max() == pytest.approx(inst.vertices[:, 0].max())
        assert handle[:, 0].min() > 0  # nothing of the handle on the -x side


def test_camera_lens_points_along_plus_x():
    for seed in SEEDS:
        inst = S.make_instance("camera", seed)
        body = part_vertices(inst, "body")
        lens = np.concatenate([part_vertices(inst, "lens"), part_vertices(inst, "glass")])
        glass = part_vertices(inst, "glass")
        assert lens.mean(0)[0] > body[:, 0].max() - 1e-9  # the barrel sits in front of the body
        assert glass[:, 0].min() > body[:, 0].max()  # the glass faces +x
        assert lens[:, 0].min() > body[:, 0].max() - 0.05
        # The lens is much narrower than the body's left-right width (z).
        assert np.ptp(lens[:, 2]) < np.ptp(body[:, 2])


def test_laptop_hinge_along_z_screen_at_back_rising():
    angles = []
    for seed in range(16):
        inst = S.make_instance("laptop", seed)
        base = part_vertices(inst, "base")
        screen = np.concatenate([part_vertices(inst, "lid"), part_vertices(inst, "display")])
        angles.append(inst.params["opening_deg"])
        assert screen.mean(0)[0] < base.mean(0)[0]  # at the back (-x)
        assert screen.mean(0)[1] > base.mean(0)[1]  # rising above the base
        top = screen[np.argmax(screen[:, 1])]
        assert top[1] == pytest.approx(inst.vertices[:, 1].max())
        assert top[0] < 0
        # Hinge along z: the lid spans the full width in z, which exceeds the base depth in x.
        assert np.ptp(screen[:, 2]) == pytest.approx(inst.sizes[2])
        assert np.ptp(base[:, 2]) > np.ptp(base[:, 0])
        # The display faces the front (+x side of the lid).
        display = part_vertices(inst, "display")
        lid = part_vertices(inst, "lid")
        assert display.mean(0)[0] > lid.mean(0)[0] - 1e-9
    assert min(angles) >= 70 and max(angles) <= 135 and np.ptp(angles) > 30


def test_open_and_closed_categories():
    for seed in SEEDS:
        bottle, can = S.make_instance("bottle", seed), S.make_instance("can", seed)
        for closed in (bottle, can):
            assert consistently_oriented(closed.triangles)  # watertight, outward
        top = bottle.vertices[:, 1].max()
        assert ray_down_first_hit_y(bottle) == pytest.approx(top, abs=1e-6)  # the cap closes it
        assert ray_down_first_hit_y(can) > can.vertices[:, 1].max() - 0.05  # lid just below the rim
        mug, bowl = S.make_instance("mug", seed), S.make_instance("bowl", seed)
        for open_top in (mug, bowl):
            lo, hi = open_top.vertices[:, 1].min(), open_top.vertices[:, 1].max()
            # Looking into it from above, the first hit is the inner bottom, near the floor.
            assert ray_down_first_hit_y(open_top) < lo + 0.3 * (hi - lo)
        assert consistently_oriented(mug.triangles) and consistently_oriented(bowl.triangles)


def test_intra_category_variety():
    def spread(category, key):
        return np.ptp([S.make_instance(category, s).params[key] for s in range(16)])

    # Raw generator units: height 1 for bottle, can and mug, rim radius 1 for bowls.
    assert spread("bottle", "body_radius") > 0.05
    necks = [S.make_instance("bottle", s).params["neck_radius"] / S.make_instance("bottle", s).params["body_radius"] for s in range(16)]
    assert np.ptp(necks) > 0.15
    assert len({S.make_instance("bottle", s).params["shoulder"] for s in range(16)}) >= 2
    assert spread("bowl", "depth") > 0.15
    assert spread("can", "radius") > 0.15
    assert len({S.make_instance("camera", s).params["kind"] for s in range(16)}) == 3
    assert spread("mug", "reach") > 0.08
    ratios = [S.make_instance("bowl", s).sizes[1] / S.make_instance("bowl", s).sizes[0] for s in range(16)]
    assert np.ptp(ratios) > 0.1


def test_instance_seeds_and_determinism():
    train = set(S.split_instance_seeds("train", 100))
    test = set(S.split_instance_seeds("test", 100))
    assert not train & test and len(train) == len(test) == 100
    assert S.instance_name("mug", 7) == "synth_mug_0007"
    with pytest.raises(ValueError):
        S.instance_seed("val", 0)
    a = S.make_instance("camera", 3)
    S.make_instance.cache_clear()
    b = S.make_instance("camera", 3)
    assert a is not b
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.triangles, b.triangles)
    assert S.make_instance("camera", 4).params != a.params
    assert not a.vertices.flags.writeable


def test_data_modules_do_not_import_torch():
    import subprocess
    import sys

    code = "import sys, mempose.data, mempose.data.shapes, mempose.data.synth; print('torch' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False"


# --------------------------------------------------------------------------------------------
# Rendering against known answers
# --------------------------------------------------------------------------------------------

def _empty_scene():
    return synth.Scene(
        objects=[], center=np.zeros(3), radius=0.3, table_color=np.full(3, 0.5, np.float32),
        table_texture=synth.Texture(), light_direction=np.array([0.0, 1.0, 0.0]),
        light_color=np.ones(3), ambient=np.full(3, 0.2), background=(np.zeros(3), np.zeros(3)),
    )


def test_depth_is_camera_z_on_a_plane():
    """Table only, camera 0.8 m up looking down at 40 deg: depth = analytic plane intersection."""
    camera = synth.RenderCamera.preset("real")
    intr = camera.intrinsics
    scene = _empty_scene()
    position = np.array([0.0, 0.8, 0.8 / math.tan(math.radians(40))])
    view = synth.CameraView(rotation=synth._look_at(position, np.zeros(3)), position=position)
    frame = synth.SceneRenderer(scene).render(view, camera, np.random.default_rng(0), noise=False)
    rng = np.random.default_rng(1)
    rows, cols = rng.integers(200, 480, 50), rng.integers(0, 640, 50)
    for v, u in zip(rows, cols):
        d_cam = np.array([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, 1.0])
        d_world = view.rotation.T @ d_cam
        t = -position[1] / d_world[1]  # ray meets y = 0
        expected_z = (view.rotation @ (position + t * d_world - position))[2]
        assert frame.depth[v, u] == round(expected_z * 1000)
    assert np.all(frame.mask == synth.BACKGROUND_ID)
    assert frame.labels["instance_ids"].shape == (0,)


def _single_object_scene(category, yaw, seed=0):
    scene = synth.compose_scene(np.random.default_rng(seed), categories=[category])
    obj = scene.objects[0]
    obj.rotation = synth._rotation_y(yaw)
    placed = obj.scale * obj.shape.vertices @ obj.rotation.T
    obj.translation = np.array([0.0, -placed[:, 1].min(), 0.0])
    scene.center = np.zeros(3)
    return scene


def test_handle_visibility_known_answer():
    """Handle at world +x (yaw 0): hidden seen from -x at table height, visible seen from +z."""
    intr = synth.RenderCamera.preset("real")
    scene = _single_object_scene("mug", 0.0)
    renderer = synth.SceneRenderer(scene)
    target = np.array([0.0, 0.05, 0.0])
    results = {}
    for name, position in {"behind": [-0.5, 0.08, 0.0], "side": [0.0, 0.25, 0.45]}.items():
        view = synth.CameraView(rotation=synth._look_at(np.array(position), target), position=np.array(position))
        frame = renderer.render(view, intr, np.random.default_rng(0), noise=False)
        assert list(frame.labels["class_ids"]) == [6]
        results[name] = int(frame.labels["handle_visibility"][0])
    assert results == {"behind": 0, "side": 1}


# --------------------------------------------------------------------------------------------
# One rendered scene, written and read back
# --------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth_frame")
    intr = synth.RenderCamera.preset("real")
    rng = np.random.default_rng(11)
    scene = synth.compose_scene(rng, "train", 8, categories=list(S.CATEGORIES))
    frames = list(synth.render_scene_frames(scene, rng, 2, intr, noise=False))
    stems = []
    for i, frame in enumerate(frames):
        stem = out / "scene_1" / f"{i:04d}"
        synth.write_frame(stem, frame)
        stems.append(stem)
    return dict(scene=scene, frames=frames, stems=stems, intr=intr)


def _read(stem):
    stem = str(stem)
    with open(stem + "_label.pkl", "rb") as f:
        labels = pickle.load(f)
    return dict(
        color=cv2.imread(stem + "_color.png"),
        depth=cv2.imread(stem + "_depth.png", cv2.IMREAD_UNCHANGED),
        mask_raw=cv2.imread(stem + "_mask.png", cv2.IMREAD_UNCHANGED),
        mask=cv2.imread(stem + "_mask.png")[:, :, 2],
        nocs=decode_coord_png(stem + "_coord.png"),
        labels=labels,
        meta=open(stem + "_meta.txt").read().splitlines(),
    )


def test_scene_composition(rendered):
    scene = rendered["scene"]
    assert sorted(o.shape.category for o in scene.objects) == sorted(S.CATEGORIES)
    for obj in scene.objects:
        world = obj.scale * obj.shape.vertices @ obj.rotation.T + obj.translation
        assert world[:, 1].min() == pytest.approx(0.0, abs=1e-9)  # standing on the table
        axis, lo, hi = synth.METRIC_SIZE_RANGES[obj.shape.category]
        assert lo - 1e-9 <= obj.scale * obj.shape.sizes[axis] <= hi + 1e-9
        np.testing.assert_allclose(obj.rotation @ obj.rotation.T, np.eye(3), atol=1e-12)
    centers = [o.translation[[0, 2]] for o in scene.objects]
    radii = [np.hypot(*(o.scale * o.shape.vertices @ o.rotation.T)[:, [0, 2]].T).max() for o in scene.objects]
    for i in range(len(centers)):
        for j in range(i):
            assert np.linalg.norm(centers[i] - centers[j]) >= radii[i] + radii[j]


def test_views_in_range():
    intr = synth.RenderCamera.preset("real")
    for seed in range(6):
        rng = np.random.default_rng(seed)
        scene = synth.compose_scene(rng)
        for i in range(4):
            view = synth.sample_view(rng, scene, i, intr)
            forward = view.rotation[2]
            elevation = math.degrees(math.asin(-forward[1]))
            assert 20 - 1e-6 <= elevation <= 60 + 1e-6
            distance = np.linalg.norm(view.position - scene.center)
            assert 0.35 < distance < 1.35
            np.testing.assert_allclose(view.rotation @ view.rotation.T, np.eye(3), atol=1e-12)
            assert np.linalg.det(view.rotation) == pytest.approx(1.0)


def test_label_file_keys_dtypes_shapes(rendered):
    for stem in rendered["stems"]:
        labels = _read(stem)["labels"]
        n = len(labels["instance_ids"])
        assert n >= 1
        expected = {
            "instance_ids": (np.integer, (n,)), "class_ids": (np.integer, (n,)), "bboxes": (np.integer, (n, 4)),
            "model_list": (np.str_, (n,)), "translations": (np.float32, (n, 3)), "rotations": (np.float32, (n, 3, 3)),
            "scales": (np.float32, (n,)), "sizes": (np.float32, (n, 3)), "handle_visibility": (np.integer, (n,)),
        }
        assert set(labels) == set(expected)
        for key, (dtype, shape) in expected.items():
            assert isinstance(labels[key], np.ndarray) and labels[key].shape == shape, key
            assert np.issubdtype(labels[key].dtype, dtype), key
        assert set(labels["class_ids"]) <= set(range(1, 7))
        np.testing.assert_allclose(np.linalg.norm(labels["sizes"], axis=1), 1.0, atol=1e-6)
        for rotation in labels["rotations"]:
            np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-5)
            assert np.linalg.det(rotation) == pytest.approx(1.0, abs=1e-5)
        for name, class_id in zip(labels["model_list"], labels["class_ids"]):
            assert name.startswith(f"synth_{S.CATEGORIES[class_id - 1]}_")
        assert all(h == 1 for h, c in zip(labels["handle_visibility"], labels["class_ids"]) if c != 6)


def test_masks_bboxes_meta_consistent(rendered):
    for stem, frame in zip(rendered["stems"], rendered["frames"]):
        data = _read(stem)
        labels, mask = data["labels"], data["mask"]
        assert data["mask_raw"].ndim == 3 and np.all(data["mask_raw"] == mask[..., None])
        np.testing.assert_array_equal(mask, frame.mask)
        ids = sorted(set(np.unique(mask)) - {synth.BACKGROUND_ID})
        assert ids == sorted(labels["instance_ids"].tolist())
        for inst_id, bbox in zip(labels["instance_ids"], labels["bboxes"]):
            sel = mask == inst_id
            assert list(bbox) == bbox_naive(sel)
            assert np.count_nonzero(sel & (data["depth"] > 0)) >= synth.MIN_VISIBLE_PIXELS
        lines = [f"{i} {c} {m}" for i, c, m in zip(labels["instance_ids"], labels["class_ids"], labels["model_list"])]
        assert data["meta"] == lines
        assert np.all(data["depth"][mask != synth.BACKGROUND_ID] > 0)  # no holes with noise off
        raw_coord = cv2.imread(str(stem) + "_coord.png")
        assert np.all(raw_coord[mask == synth.BACKGROUND_ID] == 0)
        assert data["depth"].dtype == np.uint16 and data["color"].shape == (480, 640, 3)


def _object_points(data, intr, index, limit=400):
    labels = data["labels"]
    sel = (data["mask"] == labels["instance_ids"][index]) & (data["depth"] > 0)
    pixels = np.argwhere(sel)
    if len(pixels) > limit:
        pixels = pixels[np.linspace(0, len(pixels) - 1, limit).astype(int)]
    z = data["depth"][pixels[:, 0], pixels[:, 1]] / 1000.0
    return pixels, backproject_naive(pixels, z, intr)


def test_depth_backprojects_onto_the_mesh(rendered):
    """Back-project with the intrinsics, map into the object frame by the label pose: on the mesh."""
    intr = synth.INTRINSICS_PRESETS["real"]
    by_name = {o.shape.name: o for o in rendered["scene"].objects}
    checked = 0
    for stem in rendered["stems"]:
        data = _read(stem)
        labels = data["labels"]
        for i, name in enumerate(labels["model_list"]):
            _, points = _object_points(data, intr, i)
            R, t, s = labels["rotations"][i].astype(np.float64), labels["translations"][i], float(labels["scales"][i])
            local = (points - t) @ R / s  # R^T (p - t) / s, row vectors
            shape = by_name[name].shape
            mesh = o3d.t.geometry.RaycastingScene()
            mesh.add_triangles(o3d.core.Tensor((s * shape.vertices).astype(np.float32)),
                               o3d.core.Tensor(shape.triangles.astype(np.uint32)))
            distance = mesh.compute_distance(o3d.core.Tensor((s * local).astype(np.float32))).numpy()
            assert np.percentile(distance, 99) < 2.0e-3, name
            assert distance.max() < 3.0e-3, name
            checked += 1
    assert checked >= 6


def test_nocs_map_consistent_with_pose(rendered):
    """scales * R @ nocs + t equals the back-projected point (coord.png decoded as documented)."""
    intr = synth.INTRINSICS_PRESETS["real"]
    for stem, frame in zip(rendered["stems"], rendered["frames"]):
        data = _read(stem)
        labels = data["labels"]
        for i in range(len(labels["instance_ids"])):
            pixels, points = _object_points(data, intr, i)
            nocs = data["nocs"][pixels[:, 0], pixels[:, 1]]
            assert np.all(np.abs(nocs) <= 0.5 + 1e-9)
            predicted = labels["scales"][i] * nocs @ labels["rotations"][i].T.astype(np.float64) + labels["translations"][i]
            error = np.linalg.norm(predicted - points, axis=1)
            assert np.percentile(error, 95) < 3.0e-3
            assert error.max() < 6.0e-3
            # The in-memory float NOCS is exact up to the depth quantisation.
            exact = frame.coord[pixels[:, 0], pixels[:, 1]].astype(np.float64)
            predicted = labels["scales"][i] * exact @ labels["rotations"][i].T.astype(np.float64) + labels["translations"][i]
            assert np.linalg.norm(predicted - points, axis=1).max() < 1.0e-3


def test_barycentric_nocs_matches_naive_twin(rendered):
    """NOCS of a few pixels recomputed by hand from the raw ray hits (loop per pixel)."""
    scene, intr = rendered["scene"], rendered["intr"]
    renderer = synth.SceneRenderer(scene)
    rng = np.random.default_rng(3)
    view = synth.sample_view(rng, scene, 0, intr)
    hits = renderer.cast(view, intr)
    frame = renderer.render(view, intr, rng, noise=False, hits=hits)
    ids = hits["geometry_ids"]
    candidates = np.argwhere((ids >= 1) & (ids < 1 + len(scene.objects)))
    for v, u in candidates[np.linspace(0, len(candidates) - 1, 60).astype(int)]:
        obj = scene.objects[int(ids[v, u]) - 1]
        if frame.mask[v, u] == synth.BACKGROUND_ID:
            continue  # object dropped from this frame (< 64 valid pixels)
        a, b, c = obj.shape.triangles[int(hits["primitive_ids"][v, u])]
        wu, wv = (float(x) for x in hits["primitive_uvs"][v, u])
        expected = [(1 - wu - wv) * obj.shape.vertices[a][k] + wu * obj.shape.vertices[b][k] + wv * obj.shape.vertices[c][k]
                    for k in range(3)]
        np.testing.assert_allclose(frame.coord[v, u], expected, atol=1e-6)


def test_coord_encoding_matches_naive_twin():
    rng = np.random.default_rng(0)
    coord = rng.uniform(-0.5, 0.5, (6, 7, 3))
    mask = rng.integers(0, 3, (6, 7)).astype(np.uint8)
    mask[mask == 2] = synth.BACKGROUND_ID
    encoded = synth.encode_coord(coord, mask)
    for r in range(6):
        for c in range(7):
            if mask[r, c] == synth.BACKGROUND_ID:
                assert list(encoded[r, c]) == [0, 0, 0]
                continue
            x, y, z = coord[r, c] + 0.5
            # Stored BGR, with z flipped: B = 1 - z, G = y, R = x.
            assert list(encoded[r, c]) == [round((1 - z) * 255), round(y * 255), round(x * 255)]
            decoded = encoded[r, c, ::-1] / 255.0
            decoded[2] = 1.0 - decoded[2]
            np.testing.assert_allclose(decoded - 0.5, coord[r, c], atol=0.5 / 255 + 1e-12)


def test_depth_jumps_match_naive_twin():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.4, 1.2, (9, 11))
    depth[rng.uniform(size=depth.shape) < 0.2] = 0.0
    np.testing.assert_allclose(synth.depth_jumps(depth), depth_jumps_naive(depth), atol=1e-12)


def test_noise_corrupts_depth_but_not_the_labels():
    intr = synth.RenderCamera.preset("real")
    scene = synth.compose_scene(np.random.default_rng(2), num_objects=4)
    clean = list(synth.render_scene_frames(scene, np.random.default_rng(5), 1, intr, noise=False))[0]
    noisy = list(synth.render_scene_frames(scene, np.random.default_rng(5), 1, intr, noise=True))[0]
    both = (clean.depth > 0) & (noisy.depth > 0)
    diff = np.abs(clean.depth[both].astype(np.int64) - noisy.depth[both].astype(np.int64))
    assert 0.3 < np.mean(diff) < 15.0  # mm-level noise
    assert np.count_nonzero((clean.depth > 0) & (noisy.depth == 0)) > 500  # holes
    assert not np.array_equal(clean.color, noisy.color)
    # Same view: the poses agree (objects below 64 valid pixels may drop out with noise).
    common = np.intersect1d(clean.labels["instance_ids"], noisy.labels["instance_ids"])
    assert len(common) >= 1
    for inst_id in common:
        i = list(clean.labels["instance_ids"]).index(inst_id)
        j = list(noisy.labels["instance_ids"]).index(inst_id)
        np.testing.assert_array_equal(clean.labels["translations"][i], noisy.labels["translations"][j])


# --------------------------------------------------------------------------------------------
# Driver and CLI
# --------------------------------------------------------------------------------------------

def _tree_bytes(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(Path(root).rglob("*")) if p.is_file()}


def test_same_seed_gives_byte_identical_files(tmp_path):
    kwargs = dict(frames=3, seed=4, frames_per_scene=2, progress=False)
    synth.generate(tmp_path / "a", **kwargs)
    synth.generate(tmp_path / "b", **kwargs)
    a, b = _tree_bytes(tmp_path / "a"), _tree_bytes(tmp_path / "b")
    assert len(a) == 3 * 6 + 2 and a == b
    synth.generate(tmp_path / "c", **{**kwargs, "seed": 5})
    assert _tree_bytes(tmp_path / "c")["train/scene_1/0000_color.png"] != a["train/scene_1/0000_color.png"]


def test_cli_writes_frames_list_and_dataset_json(tmp_path, capsys):
    out = tmp_path / "out"
    assert synth.main(["--out", str(out), "--frames", "3", "--frames-per-scene", "2", "--split", "test",
                       "--intrinsics-preset", "camera", "--seed", "1", "--instances-per-category", "5", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "wrote 3 frames" in printed and "s/frame" in printed
    stems = (out / "test_list.txt").read_text().splitlines()
    assert stems == ["test/scene_1/0000", "test/scene_1/0001", "test/scene_2/0000"]
    for stem in stems:
        for suffix in ("_color.png", "_depth.png", "_mask.png", "_coord.png", "_meta.txt", "_label.pkl"):
            assert (out / (stem + suffix)).is_file()
    info = json.loads((out / "dataset.json").read_text())
    split = info["splits"]["test"]
    assert split["frames"] == 3 and split["camera"] == "camera" and split["seed"] == 1
    assert split["intrinsics"] == {"fx": 577.5, "fy": 577.5, "cx": 319.5, "cy": 239.5}
    assert sum(split["objects_per_category"].values()) >= 3
    pool = {name for names in split["instance_pool"].values() for name in names}
    assert all(int(name.rsplit("_", 1)[1]) % 2 == 1 for name in pool)  # test split: odd seeds
    for stem in stems:
        with open(out / (stem + "_label.pkl"), "rb") as f:
            assert set(pickle.load(f)["model_list"]) <= pool


def test_train_and_test_instances_disjoint(tmp_path):
    synth.generate(tmp_path, frames=2, seed=0, split="train", frames_per_scene=1, instances_per_category=4, progress=False)
    synth.generate(tmp_path, frames=2, seed=0, split="test", frames_per_scene=1, instances_per_category=4, progress=False)
    info = json.loads((tmp_path / "dataset.json").read_text())
    pools = {split: {n for names in info["splits"][split]["instance_pool"].values() for n in names} for split in ("train", "test")}
    assert len(pools["train"]) == len(pools["test"]) == 6 * 4 and not pools["train"] & pools["test"]
    used = {}
    for split in ("train", "test"):
        used[split] = set()
        for stem in (tmp_path / f"{split}_list.txt").read_text().splitlines():
            with open(tmp_path / (stem + "_label.pkl"), "rb") as f:
                used[split] |= set(pickle.load(f)["model_list"])
        assert used[split] <= pools[split]
    assert not used["train"] & used["test"]


# --------------------------------------------------------------------------------------------
# --out: never overwrite what mempose-synth did not write
# --------------------------------------------------------------------------------------------

SMALL = ["--frames-per-scene", "1", "--instances-per-category", "2", "--no-noise", "--no-progress"]


def synth_cli(out, frames, *extra):
    """mempose-synth in a real subprocess -> (exit status, stderr lines)."""
    done = subprocess.run([sys.executable, "-m", "mempose.data.synth", "--out", str(out), "--frames", str(frames),
                           *SMALL, *extra], capture_output=True, text=True, timeout=300)
    return done.returncode, done.stderr.splitlines()


def test_out_refuses_a_folder_that_is_not_its_own(tmp_path):
    user = tmp_path / "photos"
    user.mkdir()
    (user / "holiday.png").write_bytes(b"not ours")
    (tmp_path / "file").write_text("a file")
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "dataset.json").write_text(json.dumps({"generator": "someone else", "splits": {}}))
    before = snapshot(tmp_path)
    for out, reason in ((user, "not empty and not a mempose-synth dataset (no dataset.json of its own)"),
                        (tmp_path / "file", "exists and is not a folder"),
                        (tmp_path / "foreign", "its dataset.json was not written by mempose-synth")):
        code, lines = synth_cli(out, 1)
        assert code == 2 and len(lines) == 1, lines
        assert lines[0].startswith(f"mempose-synth: --out {out}: {reason}"), lines
    assert_unchanged(before, tmp_path)


def test_out_replaces_its_own_split_only_with_overwrite(tmp_path):
    out = tmp_path / "data"
    assert synth.main(["--out", str(out), "--frames", "3", *SMALL, "--split", "train"]) == 0
    assert synth.main(["--out", str(out), "--frames", "1", *SMALL, "--split", "test"]) == 0  # a new split: fine
    (out / "train" / "scene_1" / "my_notes.txt").write_text("keep me")
    before = snapshot(tmp_path)
    code, lines = synth_cli(out, 2, "--split", "train")
    assert code == 2 and lines == [f"mempose-synth: --out {out}: already holds a 'train' split; pass --overwrite "
                                   f"to replace it"]
    assert_unchanged(before, tmp_path)

    # --overwrite with fewer frames: its own files are replaced or removed, the user's file stays
    assert synth.main(["--out", str(out), "--frames", "2", *SMALL, "--split", "train", "--seed", "9",
                       "--overwrite"]) == 0
    assert (out / "train_list.txt").read_text().split() == ["train/scene_1/0000", "train/scene_2/0000"]
    assert not (out / "train" / "scene_3").exists()
    assert (out / "train" / "scene_1" / "my_notes.txt").read_text() == "keep me"
    info = json.loads((out / "dataset.json").read_text())
    assert info["splits"]["train"]["seed"] == 9 and info["splits"]["train"]["frames"] == 2
    assert "test" in info["splits"] and (out / "test" / "scene_1" / "0000_color.png").is_file()

    # A file where a new frame would go that the dataset's list does not name is not its own: refused.
    (out / "train" / "scene_3").mkdir()
    (out / "train" / "scene_3" / "0000_color.png").write_bytes(b"someone's image")
    before = snapshot(tmp_path)
    code, lines = synth_cli(out, 3, "--split", "train", "--overwrite")
    assert code == 2 and len(lines) == 1 and "0000_color.png exists and is not a file of this dataset's" in lines[0]
    assert_unchanged(before, tmp_path)


# --------------------------------------------------------------------------------------------
# Camera presets and the command line (mempose.cli_common)
# --------------------------------------------------------------------------------------------

def test_intrinsics_presets_are_the_conventions_cameras(tmp_path):
    from mempose import conventions

    assert synth.INTRINSICS_PRESETS == {"real": conventions.REAL275_INTRINSICS,
                                        "camera": conventions.CAMERA25_INTRINSICS}
    camera = synth.RenderCamera.preset("camera")
    assert camera.intrinsics is conventions.CAMERA25_INTRINSICS and (camera.width, camera.height) == (640, 480)
    directions = camera.pixel_directions()
    assert directions.shape == (480, 640, 3)
    # pixel (row 10, column 600) -> ((u - cx) / fx, (v - cy) / fy, 1), no half-pixel offset
    np.testing.assert_allclose(directions[10, 600], [(600 - 319.5) / 577.5, (10 - 239.5) / 577.5, 1.0], rtol=1e-15)
    # bare intrinsics render at the NOCS image size
    assert synth.as_render_camera(conventions.CAMERA25_INTRINSICS) == camera
    with pytest.raises(ValueError, match="intrinsics preset must be one of"):
        synth.RenderCamera.preset("kinect")
    before = snapshot(tmp_path)
    with pytest.raises(synth.SynthUsageError, match=r"intrinsics preset must be one of \['camera', 'real'\]"):
        synth.generate(tmp_path / "out", 1, intrinsics_preset="kinect", progress=False)
    assert_unchanged(before, tmp_path)


def test_synth_has_no_second_intrinsics_or_frame_type():
    assert not hasattr(synth, "Intrinsics")  # one Intrinsics: mempose.conventions
    assert not hasattr(synth, "Frame")  # the rendered frame is synth.RenderedFrame (data.frames has Frame)


def test_cli_version_and_quiet(tmp_path):
    from mempose import __version__

    done = subprocess.run([sys.executable, "-m", "mempose.data.synth", "--version"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == f"mempose-synth {__version__}"
    out = tmp_path / "q"
    done = subprocess.run([sys.executable, "-m", "mempose.data.synth", "--out", str(out), "--frames", "1",
                           "--frames-per-scene", "1", "--instances-per-category", "2", "--no-noise", "--quiet"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and done.stderr == ""  # no bar on a pipe, no log lines
    assert done.stdout.splitlines() == [f"mempose-synth: wrote 1 frames (1 scenes) of 'train' to {out}"]


def test_cli_deprecated_camera_flag_and_bad_presets(tmp_path):
    out = tmp_path / "data"
    code, lines = synth_cli(out, 1, "--camera", "camera")  # the old spelling still works, with a note
    assert code == 0 and lines == ["mempose-synth: --camera is deprecated, use --intrinsics-preset camera"]
    split = json.loads((out / "dataset.json").read_text())["splits"]["train"]
    assert split["camera"] == "camera" and split["intrinsics"] == {"fx": 577.5, "fy": 577.5, "cx": 319.5, "cy": 239.5}

    before = snapshot(tmp_path)
    for extra, reason in ((["--camera", "real", "--intrinsics-preset", "camera"],
                           "--camera real and --intrinsics-preset camera disagree"),
                          (["--intrinsics-preset", "kinect"], "argument --intrinsics-preset: invalid choice: 'kinect'"),
                          (["--frames-per-scene", "0"], "argument --frames-per-scene: must be at least 1, got 0")):
        code, lines = synth_cli(tmp_path / "new", 1, *extra)
        assert code == 2 and len(lines) == 1 and lines[0].startswith(f"mempose-synth: {reason}"), lines
    assert_unchanged(before, tmp_path)
