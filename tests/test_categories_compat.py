"""Category sets and what existed before them: old checkpoints and manifests are the ``nocs`` set, an old
checkpoint still resumes, and the config, the command lines and the training labels follow the set."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from test_categories_e2e import KITCHEN, relabel_frames

from mempose.categories import HOUSECAT6D, NOCS, CategorySet, CategorySetError
from mempose.data.synth import main as synth_main
from mempose.model.checkpoint import read_checkpoint
from mempose.model.cli import main as init_main
from mempose.model.config import MemPoseConfig, get_preset
from mempose.model.network import MemPose
from mempose.runtime.manifest import MANIFEST_NAME, ManifestError, load_manifest
from mempose.train.cli import main as train_main
from mempose.train.dataset import NocsTrainDataset, canonical_symmetric_rotation, training_category_set
from mempose.train.trainer import TrainSettings, TrainUsageError, train

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    root = tmp_path_factory.mktemp("compat_frames")
    assert synth_main(["--out", str(root), "--frames", "4", "--seed", "3", "--split", "train",
                       "--frames-per-scene", "2", "--no-progress"]) == 0
    return root


def legacy(config: dict) -> dict:
    """A config dict as written before category sets: no category_set key."""
    return {key: value for key, value in config.items() if key != "category_set"}


# --------------------------------------------------------------------------------------------- config
def test_default_config_is_nocs_and_the_set_sizes_k():
    config = get_preset("tiny")
    assert config.category_set is NOCS and config.categories == NOCS.names and config.num_categories == 6
    housecat = config.replace(category_set=HOUSECAT6D)
    assert housecat.categories == HOUSECAT6D.names and housecat.num_categories == 10
    assert MemPoseConfig.from_dict(json.loads(json.dumps(housecat.to_dict()))) == housecat
    with pytest.raises(ValueError):
        config.replace(categories=("a", "b"))  # derived from the set, never set by hand


def test_a_config_without_a_set_is_nocs_and_only_nocs_may_omit_it():
    data = legacy(get_preset("tiny").to_dict())
    assert MemPoseConfig.from_dict(data) == get_preset("tiny")
    assert MemPoseConfig.from_dict(data).to_dict() == get_preset("tiny").to_dict()  # what --resume compares
    with pytest.raises(CategorySetError, match=r"categories \['a', 'b'\] without a category_set"):
        MemPoseConfig.from_dict({**data, "categories": ["a", "b"]})
    mismatched = {**get_preset("tiny").to_dict(), "categories": list(HOUSECAT6D.names)}
    with pytest.raises(CategorySetError, match="are not the names of its category set nocs v1"):
        MemPoseConfig.from_dict(mismatched)
    broken = {**get_preset("tiny").to_dict(), "category_set": {**NOCS.to_dict(), "colour": 1}}
    with pytest.raises(CategorySetError, match="config category_set: the set has unknown keys"):
        MemPoseConfig.from_dict(broken)


def test_models_tiny_pt_and_its_copy_from_before_category_sets_load_as_the_nocs_set(tmp_path):
    payload = read_checkpoint("models/tiny.pt")
    # the shipped model is a nocs model, written with the set or (the first one) before sets existed
    assert payload["config"].get("category_set", NOCS.to_dict()) == NOCS.to_dict()
    legacy_file = tmp_path / "legacy.pt"  # the same checkpoint as written before category sets
    torch.save({**payload, "config": legacy(payload["config"])}, legacy_file)
    for path in ("models/tiny.pt", legacy_file):
        model = MemPose.from_checkpoint(path)
        assert model.config.category_set == NOCS and model.memory.bank.shape[0] == 6
        # the shipped recipe's fourth cycle trains with the NOCS loss weight 6 (docs/shipped_model.md)
        preset = get_preset("tiny").replace(memory_length=model.config.memory_length,
                                            loss_weights=model.config.loss_weights)
        assert dict(model.config.loss_weights)["nocs"] == 6.0
        assert MemPoseConfig.from_dict(read_checkpoint(path)["config"]).to_dict() == preset.to_dict()


# ------------------------------------------------------------------------------------------- training
def settings(out, data, **changes) -> TrainSettings:
    base = dict(data=[str(data)], out=str(out), preset="tiny", iters=1, batch=2, seed=0, save_every=1,
                log_every=1, progress=False, threads=1, quiet=True, depth_cache_mb=0)
    base.update(changes)
    return TrainSettings(**base)


def test_a_checkpoint_from_before_category_sets_resumes(tmp_path, frames):
    out = tmp_path / "old.pt"
    train(settings(out, frames, iters=1))
    payload = torch.load(out, weights_only=False)  # this test's own file
    payload["config"] = legacy(payload["config"])
    torch.save(payload, out)
    summary = train(settings(out, frames, iters=2, resume=True))
    assert summary["iterations"] == 2
    assert read_checkpoint(out)["config"]["category_set"] == NOCS.to_dict()
    with pytest.raises(TrainUsageError, match="trained for the category set nocs v1 but this run builds "
                                              "housecat6d v1"):
        train(settings(out, frames, iters=3, resume=True, categories="housecat6d"))


def test_train_refuses_a_bad_set_file_and_a_set_the_init_checkpoint_lacks(tmp_path, frames, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**KITCHEN, "categories": KITCHEN["categories"] * 2}))
    args = ["--data", str(frames), "--iters", "1", "--batch", "2", "--no-progress", "--threads", "1"]
    assert train_main([*args, "--out", str(tmp_path / "a.pt"), "--categories", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--categories {bad}: category name 'jar' appears more than once" in err[0]
    assert not (tmp_path / "a.pt").exists()
    init = tmp_path / "init.pt"
    assert init_main(["--preset", "tiny", "--out", str(init)]) == 0
    assert train_main([*args, "--out", str(tmp_path / "b.pt"), "--init", str(init), "--categories",
                       "housecat6d"]) == 2
    assert "built for the category set nocs v1" in capsys.readouterr().err
    assert not (tmp_path / "b.pt").exists()


def test_mempose_init_builds_the_set(tmp_path, capsys):
    out = tmp_path / "hc.pt"
    assert init_main(["--preset", "tiny", "--out", str(out), "--categories", "housecat6d"]) == 0
    assert "category set housecat6d v1 (k = 10)" in capsys.readouterr().out
    model = MemPose.from_checkpoint(out)
    assert model.config.category_set == HOUSECAT6D and model.memory.bank.shape[0] == 10
    assert init_main(["--preset", "tiny", "--out", str(tmp_path / "x.pt"), "--categories", "nocs6"]) == 2
    assert "neither a built-in category set" in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()


def test_training_labels_are_canonicalised_for_the_sets_symmetric_classes(tmp_path, frames):
    root = tmp_path / "kitchen_frames"
    shutil.copytree(frames, root)
    kitchen = CategorySet.from_dict(KITCHEN)
    relabel_frames(root, kitchen)
    dataset = NocsTrainDataset(root, augment=False, categories=kitchen)
    assert dataset.categories == ("jar", "ladle") and dataset.symmetric_categories == ("jar",)
    seen = {"jar": 0, "ladle": 0}
    non_canonical_ladles = 0
    for index in range(len(dataset)):
        item = dataset[index]
        name = kitchen.names[int(item["category"])]
        rotation = item["rotation"].double().numpy()
        canonical = np.allclose(canonical_symmetric_rotation(rotation), rotation, atol=1e-5)
        seen[name] += 1
        if name == "jar":
            assert canonical, rotation
        else:
            non_canonical_ladles += not canonical
    assert seen["jar"] and seen["ladle"] and non_canonical_ladles  # ladles keep their full rotation


def test_names_alone_must_be_a_builtin_set():
    assert training_category_set(HOUSECAT6D.names) is HOUSECAT6D
    assert training_category_set(list(NOCS.names)) is NOCS
    with pytest.raises(ValueError, match="pass the CategorySet itself"):
        training_category_set(["jar", "ladle"])


# --------------------------------------------------------------------------------------------- manifest
def test_a_manifest_from_before_category_sets_loads_as_nocs(tiny_model_dir, tmp_path):
    from mempose.runtime.predictor import Predictor

    old = tmp_path / "old_model"
    shutil.copytree(tiny_model_dir, old)
    data = json.loads((old / MANIFEST_NAME).read_text())
    data["config"] = legacy(data["config"])
    (old / MANIFEST_NAME).write_text(json.dumps(data))
    manifest = load_manifest(old)
    assert manifest.category_set == NOCS and "category_set" not in manifest.config
    assert Predictor(old, threads=1).category_set == NOCS


@pytest.mark.parametrize("change, reason", [
    (lambda config: config.update(category_set=HOUSECAT6D.to_dict()), "are not the names of its category set"),
    (lambda config: config["category_set"].update(version=0), "version must be an integer >= 1"),
    (lambda config: config.update(categories=["a", "b"]) or config.pop("category_set"), "without a category_set"),
])
def test_a_manifest_with_a_bad_set_is_refused_naming_it(tiny_model_dir, tmp_path, change, reason):
    bad = tmp_path / "bad_model"
    shutil.copytree(tiny_model_dir, bad)
    data = json.loads((bad / MANIFEST_NAME).read_text())
    change(data["config"])
    if data["config"].get("categories") != data["categories"]:
        data["categories"] = data["config"]["categories"]
    (bad / MANIFEST_NAME).write_text(json.dumps(data))
    with pytest.raises(ManifestError, match=str(bad / MANIFEST_NAME) + ": .*" + reason):
        load_manifest(bad)
