"""Tests of mempose.eval.protocols and ``mempose-eval --protocol``: the metric sets of nocs, housecat6d
and wild6d on small synthetic result sets with hand-computed expectations, and the nocs protocol equal,
digit for digit, to the evaluator without a protocol."""

from __future__ import annotations

import json
import math
import pickle

import numpy as np
import pytest

from mempose.categories import HOUSECAT6D, NOCS
from mempose.eval import cli
from mempose.eval.iou import pairwise_iou_3d
from mempose.eval.metrics import evaluate, pose_errors
from mempose.eval.protocols import PROTOCOL_NAMES, evaluate_protocol, get_protocol, synset_names_of

ALL_COLUMNS = ["IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm"]
WILD6D_COLUMNS = ["IoU50", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm"]
WILD6D_CLASSES = ["bottle", "bowl", "camera", "laptop", "mug"]
POSE_COLUMNS = ["5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm"]


def rot_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def make_rt(rotation=None, translation=(0.0, 0.0, 1.0), scale=1.0) -> np.ndarray:
    rt = np.eye(4)
    rt[:3, :3] = scale * (np.eye(3) if rotation is None else np.asarray(rotation))
    rt[:3, 3] = translation
    return rt


def result(gt=(), pred=()) -> dict:
    """One result dict; gt: (class_id, rt, scales, handle_visible), pred: (class_id, rt, scales, score)."""
    gt, pred = list(gt), list(pred)
    return {
        "gt_class_ids": np.array([g[0] for g in gt], dtype=np.int32),
        "gt_RTs": np.array([g[1] for g in gt], dtype=np.float64).reshape(-1, 4, 4),
        "gt_scales": np.array([g[2] for g in gt], dtype=np.float64).reshape(-1, 3),
        "gt_handle_visibility": np.array([g[3] for g in gt], dtype=np.int32),
        "pred_class_ids": np.array([p[0] for p in pred], dtype=np.int32),
        "pred_bboxes": np.ones((len(pred), 4), dtype=np.int32),
        "pred_scores": np.array([p[3] for p in pred], dtype=np.float32),
        "pred_RTs": np.array([p[1] for p in pred], dtype=np.float64).reshape(-1, 4, 4),
        "pred_scales": np.array([p[2] for p in pred], dtype=np.float64).reshape(-1, 3),
    }


# A box whose x and z extents are equal: turned 90 degrees about its y axis it fills the same space.
ROUND_BOX = (0.08, 0.15, 0.08)


def turned_pair(class_id: int, x: float, turn: float, handle_visible: int = 1) -> tuple[tuple, tuple]:
    """A GT and a prediction of the same box at the same place, the prediction turned about y by ``turn``."""
    rotation = rot_y(25.0)
    gt = (class_id, make_rt(rotation, (x, 0.0, 1.0)), ROUND_BOX, handle_visible)
    pred = (class_id, make_rt(rotation @ rot_y(turn), (x, 0.0, 1.0)), ROUND_BOX, 0.9)
    return gt, pred


def random_nocs_results(rng: np.random.Generator, num_images: int) -> list[dict]:
    """GTs of the six NOCS classes with near, turned, missed and false detections."""
    results = []
    for _ in range(num_images):
        gt, pred = [], []
        for _ in range(int(rng.integers(0, 5))):
            class_id = int(rng.integers(1, 7))
            rt = make_rt(random_rotation(rng), rng.uniform([-0.2, -0.2, 0.5], [0.2, 0.2, 1.0]), rng.uniform(0.1, 0.3))
            scales = rng.uniform(0.3, 1.0, 3)
            gt.append((class_id, rt, scales, int(rng.integers(0, 2))))
            if rng.uniform() < 0.8:
                noisy = rt.copy()
                noisy[:3, :3] = rt[:3, :3] @ rot_y(rng.uniform(0, 360) if rng.uniform() < 0.5 else rng.normal(0, 4))
                noisy[:3, 3] += rng.normal(0, 0.02, 3)
                pred.append((class_id, noisy, scales * rng.uniform(0.9, 1.1, 3), float(rng.uniform())))
        if rng.uniform() < 0.5:
            pred.append((int(rng.integers(1, 7)), make_rt(random_rotation(rng), (0.1, 0.0, 0.8), 0.2),
                         rng.uniform(0.3, 1.0, 3), float(rng.uniform())))
        results.append(result(gt, pred))
    return results


# ----------------------------------------------------------------------------------------- nocs
@pytest.mark.parametrize("iou", ["original", "corrected"])
def test_nocs_protocol_is_the_evaluator_digit_for_digit(iou):
    results = random_nocs_results(np.random.default_rng(11), 30)
    plain = evaluate(results, iou=iou)
    protocol = evaluate_protocol(results, "nocs", iou=iou)
    assert protocol["protocol"] == "nocs"
    np.testing.assert_array_equal(protocol["iou_aps"], plain["iou_aps"])
    np.testing.assert_array_equal(protocol["pose_aps"], plain["pose_aps"])
    assert json.dumps(protocol["table"]) == json.dumps(plain["table"])  # same keys, order and digits
    assert list(protocol["table"]["mean"]) == ALL_COLUMNS and list(protocol["table"]["per_class"]) == list(NOCS.names)


def test_protocol_defaults_and_unknown_name():
    assert PROTOCOL_NAMES == ("nocs", "housecat6d", "wild6d")
    assert get_protocol("nocs").default_iou == "original" and get_protocol("housecat6d").default_iou == "original"
    assert get_protocol("wild6d").default_iou == "corrected"
    assert get_protocol("wild6d").classes == tuple(WILD6D_CLASSES)
    assert synset_names_of(HOUSECAT6D) == ["BG", "box", "bottle", "can", "cup", "remote", "teapot", "cutlery",
                                           "glass", "shoe", "tube"]
    with pytest.raises(ValueError, match="unknown protocol 'real'; known: nocs, housecat6d, wild6d"):
        get_protocol("real")


# ----------------------------------------------------------------------------------- housecat6d
def housecat_results() -> list[dict]:
    """glass and cup turned 90 degrees about y (the cup's handle hidden); bottle perfect; nothing else."""
    glass = HOUSECAT6D.class_id("glass")
    cup = HOUSECAT6D.class_id("cup")
    bottle = HOUSECAT6D.class_id("bottle")
    glass_gt, glass_pred = turned_pair(glass, -0.3, 90.0)
    cup_gt, cup_pred = turned_pair(cup, 0.0, 90.0, handle_visible=0)
    bottle_gt, bottle_pred = turned_pair(bottle, 0.3, 0.0)
    return [result([glass_gt, cup_gt], [glass_pred, cup_pred]), result([bottle_gt], [bottle_pred])]


def test_housecat6d_symmetric_classes_and_mean_over_ten():
    evaluation = evaluate_protocol(housecat_results(), "housecat6d")
    table = evaluation["table"]
    assert list(table["mean"]) == ALL_COLUMNS
    assert list(table["per_class"]) == list(HOUSECAT6D.names)
    for column in ALL_COLUMNS:  # glass: the IoU search finds the 90-degree turn, the error compares y axes
        assert table["per_class"]["glass"][column] == pytest.approx(100.0)
        assert table["per_class"]["bottle"][column] == pytest.approx(100.0)
    for column in POSE_COLUMNS:  # cup: no symmetry, and no handle rule even with the handle hidden
        assert table["per_class"]["cup"][column] == 0.0
        assert table["mean"][column] == pytest.approx((100.0 + 100.0 + 0.0) / 10)
    for name in ("box", "can", "remote", "teapot", "cutlery", "shoe", "tube"):  # absent: AP 0, in the mean
        assert all(value == 0.0 for value in table["per_class"][name].values())
    assert evaluation["num_gt_instances"] == 3 and evaluation["gt_per_class"]["glass"] == 1


def test_housecat6d_corrected_iou_keeps_glass_symmetric():
    table = evaluate_protocol(housecat_results(), "housecat6d", iou="corrected")["table"]
    # The turned round box fills the same axis-aligned box: IoU 1 for the cup too under the corrected IoU.
    assert table["per_class"]["cup"]["IoU75"] == pytest.approx(100.0)
    assert table["mean"]["IoU75"] == pytest.approx(300.0 / 10)
    assert table["per_class"]["glass"]["5deg2cm"] == pytest.approx(100.0)
    assert table["mean"]["5deg2cm"] == pytest.approx(200.0 / 10)


def test_the_same_turned_glass_is_a_miss_without_its_symmetry():
    # The housecat6d ids read under rules where glass is not symmetric (NOCS's): the turn is a 90-degree error.
    evaluation = evaluate(housecat_results(), synset_names=synset_names_of(HOUSECAT6D))
    assert evaluation["table"]["per_class"]["glass"]["5deg2cm"] == 0.0


# --------------------------------------------------------------------------------------- wild6d
def nocs_id(name: str) -> int:
    return NOCS.class_id(name)


def test_wild6d_columns_classes_and_mean_over_five():
    bottle_gt, bottle_pred = turned_pair(nocs_id("bottle"), -0.3, 0.0)
    mug_gt, mug_pred = turned_pair(nocs_id("mug"), 0.0, 0.0)
    can_gt, can_pred = turned_pair(nocs_id("can"), 0.3, 0.0)  # Wild6D has no can: ignored entirely
    evaluation = evaluate_protocol([result([bottle_gt, mug_gt, can_gt], [bottle_pred, mug_pred, can_pred])],
                                   "wild6d")
    table = evaluation["table"]
    assert list(table["mean"]) == WILD6D_COLUMNS
    assert list(table["per_class"]) == WILD6D_CLASSES
    for column in WILD6D_COLUMNS:
        assert table["mean"][column] == pytest.approx(2 * 100.0 / 5)
    assert evaluation["num_gt_instances"] == 2 and evaluation["num_pred_instances"] == 2
    assert evaluation["iou"] == "corrected"


def test_wild6d_sets_every_handle_visible():
    mug_gt, mug_pred = turned_pair(nocs_id("mug"), 0.0, 90.0, handle_visible=0)
    results = [result([mug_gt], [mug_pred])]
    # NOCS: a mug without a visible handle is symmetric, the turn is free. Wild6D: every handle is visible.
    assert evaluate_protocol(results, "nocs")["table"]["per_class"]["mug"]["5deg2cm"] == pytest.approx(100.0)
    assert evaluate_protocol(results, "wild6d")["table"]["per_class"]["mug"]["5deg2cm"] == 0.0


def cube_pair(shift_x: float, side: float) -> list[dict]:
    """A camera cube of ``side`` metres at 1 m depth and the same cube shifted by ``shift_x`` along x."""
    gt = (nocs_id("camera"), make_rt(translation=(0.0, 0.0, 1.0)), (side, side, side), 1)
    pred = (nocs_id("camera"), make_rt(translation=(shift_x, 0.0, 1.0)), (side, side, side), 0.8)
    return [result([gt], [pred])]


def test_wild6d_uses_the_axis_aligned_iou_by_default():
    # Corrected IoU of two 10 cm cubes 4 cm apart along x: (0.10 - 0.04) / (0.10 + 0.04) = 0.4286 < 0.5.
    results = cube_pair(0.04, 0.10)
    ious = {variant: float(pairwise_iou_3d(results[0]["pred_RTs"], results[0]["pred_scales"], results[0]["gt_RTs"],
                                           results[0]["gt_scales"], None, variant)[0, 0])
            for variant in ("original", "corrected")}
    assert ious["corrected"] == pytest.approx(0.06 / 0.14, rel=1e-6)
    assert ious["original"] > 0.5  # the reference quirk barely sees an x shift
    assert evaluate_protocol(results, "wild6d")["table"]["per_class"]["camera"]["IoU50"] == 0.0
    assert evaluate_protocol(results, "wild6d", iou="original")["table"]["per_class"]["camera"]["IoU50"] == \
        pytest.approx(100.0)


def test_wild6d_pre_matches_the_pose_pairs_with_its_own_iou():
    # 4 cm cubes 3.5 cm apart: corrected IoU 0.005 / 0.075 = 0.067 <= 0.1, so Wild6D's evaluator never
    # compares their poses; the error (0 degrees, 3.5 cm) is within 5 degrees 5 cm.
    results = cube_pair(0.035, 0.04)
    original = float(pairwise_iou_3d(results[0]["pred_RTs"], results[0]["pred_scales"], results[0]["gt_RTs"],
                                     results[0]["gt_scales"], None, "original")[0, 0])
    assert original > 0.1
    wild6d = evaluate_protocol(results, "wild6d")["table"]["per_class"]["camera"]
    assert wild6d["5deg5cm"] == 0.0 and wild6d["10deg5cm"] == 0.0
    with_original = evaluate_protocol(results, "wild6d", iou="original")["table"]["per_class"]["camera"]
    assert with_original["5deg5cm"] == pytest.approx(100.0) and with_original["5deg2cm"] == 0.0
    # nocs and housecat6d pre-match with the original IoU whatever the table's IoU is (AG-Pose).
    nocs = evaluate_protocol(results, "nocs", iou="corrected")["table"]["per_class"]["camera"]
    assert nocs["5deg5cm"] == pytest.approx(100.0)


def test_clipped_symmetric_rotation_error_never_nan():
    # A prediction upside down (turned 180 degrees about x) of a y-symmetric GT: the cosine of the y axes
    # is -1 up to rounding; unclipped it sometimes falls below -1 (NaN: a match by the reference's rule).
    rng = np.random.default_rng(3)
    flip = np.diag([1.0, -1.0, -1.0])
    unclipped_nan = 0
    for _ in range(200):
        rotation = random_rotation(rng)
        gt = make_rt(rotation)[None]
        pred = make_rt(rotation @ flip)[None]
        codes = np.array([1])
        clipped = pose_errors(pred, gt, codes, clip_y_symmetric=True)[0, 0, 0]
        assert clipped == pytest.approx(180.0)
        unclipped_nan += int(np.isnan(pose_errors(pred, gt, codes)[0, 0, 0]))
    assert unclipped_nan > 0


# ------------------------------------------------------------------------------------------- CLI
def write_pickle(path, payload) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as handle:
        pickle.dump(payload, handle)


def table_lines(printed: str) -> list[str]:
    """The AP table's lines (a recall table follows it when the scores tie)."""
    ap_part = printed.partition("has the same score")[0]
    return [line for line in ap_part.splitlines() if line.startswith("| ")]


def test_cli_housecat6d_prints_ten_classes_and_writes_protocol(tmp_path, capsys):
    for k, entry in enumerate(housecat_results()):
        write_pickle(tmp_path / "results" / f"results_{k}.pkl", entry)
    out_json = tmp_path / "m.json"
    assert cli.main([str(tmp_path / "results"), "--protocol", "housecat6d", "--json", str(out_json)]) == 0
    printed = capsys.readouterr().out
    assert "protocol housecat6d (HouseCat6D)" in printed
    lines = table_lines(printed)
    assert lines[0] == "| class | IoU25 | IoU50 | IoU75 | 5°2cm | 5°5cm | 10°2cm | 10°5cm |"
    assert [line.split("|")[1].strip() for line in lines[1:]] == ["mean", *HOUSECAT6D.names]
    assert lines[1].split("|")[5].strip() == "20.0"  # mean 5°2cm: (100 + 100 + 0) / 10
    data = json.loads(out_json.read_text())
    assert list(data) == ["protocol", "category_set", "mean", "per_class", "pose_recall", "tied_score_classes"]
    assert list(data["pose_recall"]["per_class"]) == list(HOUSECAT6D.names)
    assert data["protocol"] == "housecat6d" and data["category_set"] == "housecat6d v1"
    assert data["mean"]["5deg2cm"] == pytest.approx(20.0)


def test_cli_wild6d_prints_its_five_columns(tmp_path, capsys):
    bottle_gt, bottle_pred = turned_pair(nocs_id("bottle"), -0.3, 0.0)
    write_pickle(tmp_path / "r.pkl", result([bottle_gt], [bottle_pred]))
    assert cli.main([str(tmp_path / "r.pkl"), "--protocol", "wild6d"]) == 0
    printed = capsys.readouterr().out
    assert "3D IoU: corrected" in printed
    lines = table_lines(printed)
    assert lines[0] == "| class | IoU50 | 5°2cm | 5°5cm | 10°2cm | 10°5cm |"
    assert [line.split("|")[1].strip() for line in lines[1:]] == ["mean", *WILD6D_CLASSES]
    assert [cell.strip() for cell in lines[1].split("|")[2:-1]] == ["20.0"] * 5


def test_cli_unknown_protocol_is_one_line_exit_2(tmp_path, capsys):
    write_pickle(tmp_path / "r.pkl", result())
    assert cli.main([str(tmp_path / "r.pkl"), "--protocol", "real275"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mempose-eval: ") and "real275" in err[0]


USER_SET = {"name": "kitchen", "version": 2,
            "categories": [{"name": "jar", "class_id": 1, "symmetry": "y"}, {"name": "bracket", "class_id": 2}]}


def test_cli_categories_scores_a_user_set_with_its_symmetry(tmp_path, capsys):
    set_file = tmp_path / "kitchen.json"
    set_file.write_text(json.dumps(USER_SET))
    jar_gt, jar_pred = turned_pair(1, -0.2, 90.0)
    bracket_gt, bracket_pred = turned_pair(2, 0.2, 90.0)
    write_pickle(tmp_path / "r.pkl", result([jar_gt, bracket_gt], [jar_pred, bracket_pred]))
    out_json = tmp_path / "m.json"
    assert cli.main([str(tmp_path / "r.pkl"), "--categories", str(set_file), "--json", str(out_json)]) == 0
    printed = capsys.readouterr().out
    assert "protocol categories (category set kitchen v2)" in printed
    lines = table_lines(printed)
    assert [line.split("|")[1].strip() for line in lines[1:]] == ["mean", "jar", "bracket"]
    data = json.loads(out_json.read_text())
    assert data["protocol"] == "categories" and data["category_set"] == "kitchen v2"
    # jar is y-symmetric: the turn is free; bracket is not: a 90-degree error. Mean over the two.
    assert data["per_class"]["jar"]["5deg2cm"] == pytest.approx(100.0)
    assert data["per_class"]["bracket"]["5deg2cm"] == 0.0
    assert data["mean"]["5deg2cm"] == pytest.approx(50.0)
    # The same pickles read as NOCS ids 1, 2 (bottle, bowl: both symmetric), mean over six classes.
    assert cli.main([str(tmp_path / "r.pkl"), "--json", str(out_json), "--overwrite"]) == 0
    nocs = json.loads(out_json.read_text())
    assert nocs["mean"]["5deg2cm"] == pytest.approx(200.0 / 6)


def test_cli_categories_builtin_nocs_gives_the_nocs_numbers(tmp_path, capsys):
    results = random_nocs_results(np.random.default_rng(5), 12)
    write_pickle(tmp_path / "all.pkl", results)
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    assert cli.main([str(tmp_path / "all.pkl"), "--json", str(a)]) == 0
    assert cli.main([str(tmp_path / "all.pkl"), "--categories", "nocs", "--json", str(b)]) == 0
    first, second = json.loads(a.read_text()), json.loads(b.read_text())
    assert second.pop("protocol") == "categories" and second.pop("category_set") == "nocs v1"
    assert first == second


@pytest.mark.parametrize("argv, reason", [
    (["--protocol", "nocs", "--categories", "nocs"], "give --protocol or --categories, not both"),
    (["--categories", "kitchn"], "kitchn: neither a built-in category set"),
    (["--categories", "missing.json"], "missing.json: cannot read the category set"),
])
def test_cli_categories_usage_errors(tmp_path, capsys, argv, reason):
    write_pickle(tmp_path / "r.pkl", result())
    assert cli.main([str(tmp_path / "r.pkl"), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mempose-eval: ") and reason in err[0], err
