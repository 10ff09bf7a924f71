"""COCO-results detections: the RLE codec and the polygon rasteriser against pycocotools, and the file reader."""
from __future__ import annotations

import json

import numpy as np
import pytest

from mempose.data.detections import (
    DetectionError,
    decode_rle,
    encode_rle,
    polygon_mask,
    read_category_names,
    read_detections,
)

# Encodings written by pycocotools 2.0 (mask.encode / frPyObjects + merge) for the masks built below.
SMALL_COUNTS = "7330:N"  # 6x5: rows 1-3 of columns 1-2, and pixel (5, 4)
POLYGON = [10.2, 5.5, 30.7, 8.1, 25.3, 40.9, 4.4, 30.0]
POLYGON_COUNTS = "U71]15K4L5K4K6M201O001O001O010O001O001O001O01O0J6J6J6J6JP>"  # 50x40, 631 pixels


def small_mask() -> np.ndarray:
    mask = np.zeros((6, 5), dtype=bool)
    mask[1:4, 1:3] = True
    mask[5, 4] = True
    return mask


def test_known_compressed_rle_decodes_and_encodes():
    assert np.array_equal(decode_rle({"size": [6, 5], "counts": SMALL_COUNTS}), small_mask())
    assert encode_rle(small_mask()) == {"size": [6, 5], "counts": SMALL_COUNTS}
    assert np.array_equal(decode_rle({"size": [6, 5], "counts": SMALL_COUNTS.encode()}), small_mask())


def test_uncompressed_rle_is_column_major_starting_with_background():
    # column 0: 6 background; column 1: 1 bg, 3 fg, 2 bg; column 2: 1 bg, 3 fg, ...
    runs = [7, 3, 3, 3, 13, 1]
    assert np.array_equal(decode_rle({"size": [6, 5], "counts": runs}), small_mask())
    first_pixel_set = np.zeros((2, 2), dtype=bool)
    first_pixel_set[0, 0] = True
    assert np.array_equal(decode_rle({"size": [2, 2], "counts": [0, 1, 3]}), first_pixel_set)


def test_known_polygon_rasterises_like_pycocotools():
    expected = decode_rle({"size": [50, 40], "counts": POLYGON_COUNTS})
    assert expected.sum() == 631
    assert np.array_equal(polygon_mask([POLYGON], 50, 40), expected)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # pycocotools vs NumPy 2
def test_random_masks_and_polygons_match_pycocotools():
    cocomask = pytest.importorskip("pycocotools.mask")
    rng = np.random.default_rng(0)
    for _ in range(100):
        h, w = (int(v) for v in rng.integers(1, 60, size=2))
        mask = rng.random((h, w)) < rng.random()
        ref = cocomask.encode(np.asfortranarray(mask.astype(np.uint8)))
        assert encode_rle(mask)["counts"] == ref["counts"].decode()
        assert np.array_equal(decode_rle(ref), mask)
    for _ in range(100):
        h, w = (int(v) for v in rng.integers(5, 80, size=2))
        k = int(rng.integers(3, 9))
        polygon = np.stack([rng.uniform(-5, w + 5, k), rng.uniform(-5, h + 5, k)], 1).reshape(-1).tolist()
        ref = cocomask.decode(cocomask.merge(cocomask.frPyObjects([polygon], h, w))).astype(bool)
        assert np.array_equal(polygon_mask([polygon], h, w), ref)


@pytest.mark.parametrize("rle, reason", [
    ({"size": [6, 5], "counts": [7, 3]}, "sum to 10"),
    ({"size": [6, 5], "counts": "733h"}, "ends inside a number"),
    ({"size": [6, 5], "counts": "7 30"}, "not in the compressed RLE alphabet"),
    ({"counts": [30]}, "needs 'size'"),
    ({"size": [6, 5], "counts": [40, -10]}, "negative run"),
    ({"size": [6, 5], "counts": 3.5}, "compressed string or a list"),
])
def test_malformed_rle_is_refused(rle, reason):
    with pytest.raises(ValueError, match=reason):
        decode_rle(rle)


def test_read_detections_by_name_and_by_id(tmp_path):
    (tmp_path / "categories.json").write_text(json.dumps([{"id": 2, "name": "bowl"}]))
    records = [
        {"category": "mug", "score": 0.9, "segmentation": {"size": [6, 5], "counts": SMALL_COUNTS}},
        {"category_id": 2, "score": 0.5, "segmentation": [[0, 0, 4, 0, 4, 3]], "bbox": [0, 0, 4, 3]},
    ]
    (tmp_path / "000000.json").write_text(json.dumps(records))
    names = read_category_names(tmp_path)
    assert names == {2: "bowl"}
    found = read_detections(tmp_path / "000000.json", (6, 5), names)
    assert [(d.category, d.score) for d in found] == [("mug", 0.9), ("bowl", 0.5)]
    assert np.array_equal(found[0].mask, small_mask())
    assert found[1].mask.shape == (6, 5) and found[1].mask.any()
    (tmp_path / "wrapped.json").write_text(json.dumps({"detections": records[:1]}))
    assert len(read_detections(tmp_path / "wrapped.json", (6, 5))) == 1


@pytest.mark.parametrize("content, reason", [
    ("{not json", "cannot read the detections as JSON"),
    (json.dumps({"a": 1}), "list of detection records"),
    (json.dumps([3]), "detection 0: must be a JSON object"),
    (json.dumps([{"score": 1.0, "segmentation": [[0, 0, 1, 0, 1, 1]]}]), "needs a category name"),
    (json.dumps([{"category_id": 7, "segmentation": [[0, 0, 1, 0, 1, 1]]}]), "no name"),
    (json.dumps([{"category": "mug", "score": "high", "segmentation": [[0, 0, 1, 0, 1, 1]]}]), "score must be"),
    (json.dumps([{"category": "mug", "segmentation": {"size": [4, 4], "counts": [16]}}]), "not the frame's"),
    (json.dumps([{"category": "mug", "segmentation": [[0, 0, 1, 1]]}]), "at least 3"),
    (json.dumps([{"category": "mug"}]), "COCO RLE object or a list of polygons"),
])
def test_malformed_detection_files_name_the_file_and_reason(tmp_path, content, reason):
    path = tmp_path / "f.json"
    path.write_text(content)
    with pytest.raises(DetectionError, match=reason) as info:
        read_detections(path, (6, 5))
    assert str(path) in str(info.value)
