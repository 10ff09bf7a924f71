"""mempose-synth --meshes DIR --categories FILE: a user's meshes rendered into the NOCS layout.

The meshes are written here as plain OBJ / PLY text (and one glTF through open3d's writer), the frames
are rendered by the real CLI and read back by the NOCS reader; the check is the pose the labels claim,
``p_cam = s R p_nocs + t``, against the back-projected depth and the decoded ``_coord.png``.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from mempose.categories import load_category_set
from mempose.conventions import NOCS_CATEGORIES
from mempose.data import synth, user_meshes
from mempose.data.nocs_layout import find_nocs_frames, read_nocs_coord, read_nocs_frame
from mempose.data.pose_labels import label_similarity_transforms
from mempose.data.segmentation import gt_from_segmentation

SET = {"name": "kitchen", "version": 1,
       "categories": [{"name": "bracket", "class_id": 1}, {"name": "jar", "class_id": 2, "symmetry": "y"}]}
# The L-shaped bracket as written (x 0..3, y 0..2, z 0..1, in file units x10, shifted): its NOCS sizes.
BRACKET_SIZES = np.array([3.0, 2.0, 1.0]) / np.sqrt(14.0)
JAR_SIZES = np.array([2.0, 3.0, 2.0]) / np.sqrt(17.0)  # cylinder radius 1, height 3
FLAGS = ["--frames-per-scene", "2", "--no-progress", "--quiet"]


def _box(lo, hi):
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    vertices = [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0),
                (x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)]
    faces = [(0, 2, 1), (0, 3, 2), (4, 5, 6), (4, 6, 7), (0, 1, 5), (0, 5, 4),
             (3, 7, 6), (3, 6, 2), (0, 4, 7), (0, 7, 3), (1, 2, 6), (1, 6, 5)]
    return np.array(vertices, float), np.array(faces)


def l_shape():
    """An asymmetric L: a 3x1x1 bar along +x with a 1x1x1 block on its -x end (no rotation maps it onto itself)."""
    (va, fa), (vb, fb) = _box((0, 0, 0), (3, 1, 1)), _box((0, 1, 0), (1, 2, 1))
    return np.concatenate([va, vb]) * 10.0 + [5.0, 0.0, -2.0], np.concatenate([fa, fb + 8])


def cylinder(segments=32):
    angle = 2 * np.pi * np.arange(segments) / segments
    bottom = np.stack([np.cos(angle), np.zeros(segments), np.sin(angle)], 1)
    vertices = np.concatenate([bottom, bottom + [0, 3, 0], [[0, 0, 0], [0, 3, 0]]])
    faces = []
    for i in range(segments):
        j = (i + 1) % segments
        faces += [(i, segments + i, j), (j, segments + i, segments + j),
                  (2 * segments, i, j), (2 * segments + 1, segments + j, segments + i)]
    return vertices, np.array(faces)


def write_obj(path, vertices, faces):
    path.write_text("# written by test_synth_meshes\n" + "".join(f"v {x} {y} {z}\n" for x, y, z in vertices)
                    + "".join(f"f {i + 1} {j + 1} {k + 1}\n" for i, j, k in faces))


def write_ply(path, vertices, faces):
    header = (f"ply\nformat ascii 1.0\nelement vertex {len(vertices)}\nproperty float x\nproperty float y\n"
              f"property float z\nelement face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    path.write_text(header + "".join(f"{x} {y} {z}\n" for x, y, z in vertices)
                    + "".join(f"3 {i} {j} {k}\n" for i, j, k in faces))


def make_library(root: Path) -> tuple[Path, Path]:
    """``root/meshes/{bracket,jar}`` (OBJ + PLY) and ``root/set.json``; returns (meshes, set file)."""
    meshes = root / "meshes"
    (meshes / "bracket").mkdir(parents=True)
    (meshes / "jar").mkdir()
    write_obj(meshes / "bracket" / "l_shape.obj", *l_shape())
    (meshes / "bracket" / "l_shape.mtl").write_text("newmtl none\n")  # not a mesh: ignored
    write_ply(meshes / "jar" / "cylinder.ply", *cylinder())
    set_file = root / "set.json"
    set_file.write_text(json.dumps(SET))
    return meshes, set_file


def render(out: Path, meshes: Path, set_file: Path, *extra: str, frames: int = 4) -> int:
    return synth.main(["--meshes", str(meshes), "--categories", str(set_file), "--out", str(out),
                       "--frames", str(frames), *FLAGS, *extra])


def tree_hashes(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    return make_library(tmp_path_factory.mktemp("library"))


@pytest.fixture(scope="module")
def clean_frames(library, tmp_path_factory):
    out = tmp_path_factory.mktemp("clean") / "out"
    assert render(out, *library, "--no-noise", "--seed", "3") == 0
    return out


def test_pose_labels_match_depth_and_coord_maps(clean_frames, library):
    category_set = load_category_set(library[1])
    stems = find_nocs_frames(clean_frames)
    assert len(stems) == 4
    checked = {"bracket": 0, "jar": 0}
    for stem in stems:
        frame = read_nocs_frame(clean_frames, stem, category_set=category_set)
        coords, valid = read_nocs_coord(clean_frames, stem)
        k = frame.intrinsics
        gt = frame.gt
        assert set(gt["class_ids"].tolist()) <= {1, 2}
        gt_rts = label_similarity_transforms(gt)  # the evaluator's gt_RTs: scale back out as cbrt(det)
        np.testing.assert_allclose(np.cbrt(np.linalg.det(gt_rts[:, :3, :3])), gt["scales"], rtol=1e-6)
        rebuilt = gt_from_segmentation({"gt_RTs": gt_rts, "gt_class_ids": gt["class_ids"]})
        np.testing.assert_allclose(rebuilt["rotations"], gt["rotations"], atol=1e-6)
        np.testing.assert_allclose(rebuilt["translations"], gt["translations"], atol=1e-6)
        for index, instance in enumerate(frame.instances):
            assert instance.category == ("bracket" if gt["class_ids"][index] == 1 else "jar")
            sizes = BRACKET_SIZES if instance.category == "bracket" else JAR_SIZES
            np.testing.assert_allclose(gt["sizes"][index], sizes, atol=1e-6)
            assert 0.10 <= gt["scales"][index] <= 0.40
            assert gt["model_list"][index] == {"bracket": "bracket/l_shape.obj", "jar": "jar/cylinder.ply"}[
                instance.category]
            pixels = frame.mask_of(instance) & (frame.depth_m > 0) & valid
            v, u = np.nonzero(pixels)
            z = frame.depth_m[v, u].astype(np.float64)
            ray = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(z)], 1)
            measured = ray * z[:, None]
            nocs = coords[v, u].astype(np.float64)
            assert np.all(np.abs(nocs) <= sizes / 2 + 1.0 / 255)  # inside the normalised box
            rotation = gt["rotations"][index].astype(np.float64)
            scale = float(gt["scales"][index])
            claimed = scale * nocs @ rotation.T + gt["translations"][index]
            np.testing.assert_allclose(nocs @ gt_rts[index, :3, :3].T + gt_rts[index, :3, 3], claimed, atol=1e-6)
            error_mm = 1000 * np.linalg.norm(claimed - measured, axis=1)
            # The files' quantisation is the whole error: depth in whole mm (half a mm along the ray) and
            # the coord map in steps of 1/255 of the unit box (half a step per axis); 0.02 mm for float32.
            bound_mm = 1000 * scale * (0.5 / 255) * np.sqrt(3) + 0.5 * np.linalg.norm(ray, axis=1) + 0.02
            assert np.all(error_mm <= bound_mm), (stem, instance, float(np.max(error_mm - bound_mm)))
            assert error_mm.max() < 2.0 and np.median(error_mm) < 1.0, (stem, instance)
            np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-5)
            checked[instance.category] += 1
    assert checked["bracket"] > 0 and checked["jar"] > 0, checked


def test_dataset_json_records_the_set_and_the_meshes(clean_frames, library):
    record = json.loads((clean_frames / "dataset.json").read_text())["splits"]["train"]
    assert record["category_set"] == load_category_set(library[1]).to_dict()
    assert record["instance_pool"] == {"bracket": ["bracket/l_shape.obj"], "jar": ["jar/cylinder.ply"]}
    assert record["mesh_diagonal"] == [0.1, 0.4] and record["meshes"] == str(library[0])
    assert sum(record["objects_per_category"].values()) > 0
    assert "mug_origin" not in record


def test_noisy_frames_are_deterministic_and_have_holes(library, tmp_path):
    assert render(tmp_path / "a", *library, "--seed", "7") == 0
    assert render(tmp_path / "b", *library, "--seed", "7") == 0
    hashes = tree_hashes(tmp_path / "a")
    assert hashes == tree_hashes(tmp_path / "b") and len(hashes) == 4 * 6 + 2
    assert render(tmp_path / "c", *library, "--seed", "8") == 0
    assert tree_hashes(tmp_path / "c") != hashes
    category_set = load_category_set(library[1])
    holes = 0
    for stem in find_nocs_frames(tmp_path / "a"):
        frame = read_nocs_frame(tmp_path / "a", stem, category_set=category_set)
        objects = frame.instance_mask > 0
        holes += int(np.count_nonzero(objects & (frame.depth_m == 0)))
    assert holes > 0  # the procedural objects' sensor model: dropouts on the objects too


def test_gltf_meshes_and_a_built_in_set_name(tmp_path):
    import open3d as o3d

    meshes = tmp_path / "meshes"
    for name in NOCS_CATEGORIES:
        (meshes / name).mkdir(parents=True)
        vertices, faces = cylinder(16) if name in ("bottle", "can", "bowl") else l_shape()
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces))
        assert o3d.io.write_triangle_mesh(str(meshes / name / "part.gltf"), mesh)
    out = tmp_path / "out"
    assert synth.main(["--meshes", str(meshes), "--categories", "nocs", "--out", str(out), "--frames", "1",
                       *FLAGS, "--no-noise"]) == 0
    frame = read_nocs_frame(out, find_nocs_frames(out)[0])  # NOCS class ids: the default reader
    assert frame.instances and all(i.category in NOCS_CATEGORIES for i in frame.instances)
    assert all(name.endswith("/part.gltf") for name in frame.gt["model_list"])


def _refused(capsys, args, out: Path, match: str):
    assert synth.main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mempose-synth: ") and match in err[0], err
    assert not out.exists()  # refused before any work


@pytest.mark.parametrize("case", ["no_dir", "unknown_folder", "missing_folder", "no_mesh_files", "unreadable",
                                  "empty_obj", "degenerate", "too_many_triangles", "too_big_file", "bad_set"])
def test_refusals_are_one_line_and_write_nothing(case, tmp_path, capsys, monkeypatch):
    meshes, set_file = make_library(tmp_path)
    out = tmp_path / "out"
    expect = {
        "no_dir": "not a folder", "unknown_folder": "folder 'spoon' is not a category of the set kitchen v1",
        "missing_folder": "no folder 'jar'", "no_mesh_files": "no mesh files",
        "unreadable": "cannot read a triangle mesh", "empty_obj": "cannot read a triangle mesh",
        "degenerate": "degenerate mesh", "too_many_triangles": "above the caps",
        "too_big_file": "a mesh file may have", "bad_set": "kitchen.json",
    }[case]
    if case == "no_dir":
        meshes = tmp_path / "nowhere"
    elif case == "unknown_folder":
        (meshes / "spoon").mkdir()
        write_obj(meshes / "spoon" / "a.obj", *l_shape())
    elif case == "missing_folder":
        (meshes / "jar" / "cylinder.ply").unlink()
        (meshes / "jar").rmdir()
    elif case == "no_mesh_files":
        (meshes / "jar" / "cylinder.ply").rename(meshes / "jar" / "cylinder.txt")
    elif case == "unreadable":
        (meshes / "jar" / "broken.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nprx\n")
        expect = "broken.ply: cannot read a triangle mesh"
    elif case == "empty_obj":
        (meshes / "jar" / "empty.obj").write_text("")
    elif case == "degenerate":
        write_obj(meshes / "jar" / "flat.obj", [(0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)], [(0, 1, 2), (0, 2, 3)])
        expect = "flat.obj: degenerate mesh"
    elif case == "too_many_triangles":
        monkeypatch.setattr(user_meshes, "MAX_MESH_TRIANGLES", 20)  # the L has 24
    elif case == "too_big_file":
        monkeypatch.setattr(user_meshes, "MAX_MESH_FILE_BYTES", 100)
    elif case == "bad_set":
        set_file = tmp_path / "kitchen.json"
        set_file.write_text('{"name": "kitchen", "version": 1, "categories": []}')
    _refused(capsys, ["--meshes", str(meshes), "--categories", str(set_file), "--out", str(out), "--frames", "2",
                      *FLAGS], out, expect)


@pytest.mark.parametrize("args, match", [
    (["--meshes", "M"], "--meshes needs --categories"),
    (["--categories", "nocs"], "give --meshes DIR too"),
    (["--meshes", "M", "--categories", "nocs", "--mug-origin", "box"], "--mug-origin applies to the procedural"),
    (["--meshes", "M", "--categories", "nocs", "--instances-per-category", "3"], "--instances-per-category applies"),
    (["--mesh-diagonal", "0.1", "0.2"], "--mesh-diagonal applies to --meshes only"),
    (["--meshes", "M", "--categories", "nocs", "--mesh-diagonal", "0.3", "0.2"], "--mesh-diagonal must be LOW <= HIGH"),
])
def test_flag_combinations_refused(args, match, tmp_path, capsys):
    out = tmp_path / "out"
    _refused(capsys, [*args, "--out", str(out), "--frames", "1", *FLAGS], out, match)


def test_mesh_normalisation_rule():
    vertices, faces = l_shape()
    shape = user_meshes.mesh_shape("bracket", 1, "bracket/l", np.concatenate([vertices, [[1e3, 1e3, 1e3]]]), faces)
    # The unreferenced far vertex is dropped; the tight box is centred at 0 with diagonal 1, axes as in the file.
    np.testing.assert_allclose(shape.vertices.min(0), -BRACKET_SIZES / 2, atol=1e-12)
    np.testing.assert_allclose(shape.vertices.max(0), BRACKET_SIZES / 2, atol=1e-12)
    np.testing.assert_allclose(shape.sizes, BRACKET_SIZES, atol=1e-12)
    block = shape.vertices[shape.vertices[:, 1] > 0.5 * BRACKET_SIZES[1] - 1e-9]
    assert np.all(block[:, 0] <= -BRACKET_SIZES[0] / 2 + BRACKET_SIZES[0] / 3 + 1e-9)  # the block stays on -x


def test_unreadable_mesh_refusal_is_one_line_from_a_real_process(tmp_path):
    # open3d's PLY parser (RPly) writes its own complaint to the C-level stderr; the refusal stays one line.
    import subprocess
    import sys

    meshes, set_file = make_library(tmp_path)
    (meshes / "jar" / "broken.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nprx\n")
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "mempose.data.synth", "--meshes", str(meshes), "--categories",
                           str(set_file), "--out", str(out), "--frames", "1", "--no-progress"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.splitlines() == [f"mempose-synth: {meshes / 'jar' / 'broken.ply'}: cannot read a triangle "
                                        f"mesh from it (unreadable, empty or no faces)"]
    assert not out.exists()


@pytest.mark.slow
def test_a_two_class_model_from_meshes_trains_exports_and_runs(library, tmp_path):
    # Issue 15's acceptance for a user set built from meshes, through the console scripts: the frames come
    # from mempose-synth --meshes (class ids of the set as rendered, nothing relabelled).
    import subprocess
    import sys

    bin_dir = Path(sys.executable).parent
    meshes, set_file = library

    def tool(name, *args):
        done = subprocess.run([str(bin_dir / name), *args], capture_output=True, text=True, timeout=900)
        assert done.returncode == 0, f"{name} {' '.join(args)}\n{done.stdout}\n{done.stderr}"
        return done

    data = tmp_path / "data"
    common = ["--meshes", str(meshes), "--categories", str(set_file), "--out", str(data), "--frames-per-scene", "2",
              "--no-progress", "--quiet"]
    tool("mempose-synth", *common, "--frames", "4")
    tool("mempose-synth", *common, "--frames", "2", "--split", "test", "--seed", "1")
    tool("mempose-train", "--data", str(data / "train"), "--categories", str(set_file), "--iters", "2", "--batch", "2",
         "--out", str(tmp_path / "ckpt.pt"), "--threads", "1", "--no-progress", "--save-every", "2")
    tool("mempose-export", str(tmp_path / "ckpt.pt"), "-o", str(tmp_path / "model"), "--verify-frames", "1")
    tool("mempose-run", "--model", str(tmp_path / "model"), "--images", str(data / "test"), "--out",
         str(tmp_path / "run"), "--no-progress", "--threads", "1")
    from mempose.runtime.manifest import load_manifest

    category_set = load_category_set(set_file)
    manifest = load_manifest(tmp_path / "model")
    assert manifest.category_set == category_set and manifest.verification["passed"] is True
    lines = [json.loads(line) for line in (tmp_path / "run" / "poses.jsonl").read_text().splitlines()]
    objects = [o for line in lines for o in line["objects"]]
    assert len(lines) == 2 and objects and {o["category"] for o in objects} <= {"bracket", "jar"}
    assert all(np.isfinite(np.asarray(o["T"])).all() for o in objects if o["status"] == "ok")
    for line in lines:  # the run read the rendered labels with the set's ids: one pose per labelled object
        frame = read_nocs_frame(data / "test", line["frame"], category_set=category_set)
        assert [o["category"] for o in line["objects"]] == [i.category for i in frame.instances]
