import json
import pickle

import numpy as np
import pandas as pd
import pytest

from datasetequity import LikelihoodBank
from datasetequity.cli import main
from datasetequity.sources import create_source, devkit_splits

from fakes import KITTI_SPLITS, make_bdd100k, make_kitti, make_nuscenes, make_waymo



@pytest.fixture(scope="module")
def kitti(tmp_path_factory, photos):
    return make_kitti(tmp_path_factory.mktemp("k"), photos)


@pytest.fixture(scope="module")
def nuscenes(tmp_path_factory, photos):
    return make_nuscenes(tmp_path_factory.mktemp("n"), photos)


@pytest.fixture(scope="module")
def waymo(tmp_path_factory, photos):
    return make_waymo(tmp_path_factory.mktemp("w"), photos)


@pytest.fixture(scope="module")
def bdd(tmp_path_factory, photos):
    return make_bdd100k(tmp_path_factory.mktemp("b"), photos)


# -- KITTI ------------------------------------------------------------------------------
def test_kitti_splits_ids_and_labels(kitti, tmp_path):
    train = create_source("kitti", kitti, split="train").samples()
    assert [s.sample_id for s in train] == KITTI_SPLITS["train"]
    assert train[0].path == kitti / "training" / "image_2" / "000000.png"
    assert train[0].metadata["n_car"] == 1 and train[0].metadata["n_pedestrian"] == 0
    # frame k of trainval has k % 3 + 1 cars and k % 2 pedestrians; DontCare is not counted
    assert train[3].metadata["n_car"] == 3 and train[3].metadata["n_pedestrian"] == 1 and train[3].metadata["n_objects"] == 4
    assert [s.sample_id for s in create_source("kitti", kitti, split="val").samples()] == KITTI_SPLITS["val"]
    assert len(create_source("kitti", kitti, split="trainval").samples()) == 8
    test = create_source("kitti", kitti, split="test").samples()
    assert test[0].path.parent == kitti / "testing" / "image_2" and "n_car" not in test[0].metadata
    # DD3D's split folder alone is enough.
    (tmp_path / "only_mv3d").mkdir()
    import shutil

    shutil.copytree(kitti / "training", tmp_path / "only_mv3d" / "training")
    shutil.copytree(kitti / "mv3d_kitti_splits", tmp_path / "only_mv3d" / "mv3d_kitti_splits")
    assert [s.sample_id for s in create_source("kitti", tmp_path / "only_mv3d").samples()] == KITTI_SPLITS["train"]


def test_kitti_errors_name_the_expected_paths(kitti, tmp_path):
    with pytest.raises(FileNotFoundError, match=r"expected the folder .*training/image_2"):
        create_source("kitti", tmp_path)
    (tmp_path / "training" / "image_2").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=r"ImageSets/train.txt or .*mv3d_kitti_splits/train.txt"):
        create_source("kitti", tmp_path).samples()
    with pytest.raises(ValueError, match="KITTI split must be one of"):
        create_source("kitti", kitti, split="training")


def test_kitti_analyze_and_dd3d_export(kitti, tmp_path):
    out = tmp_path / "run"
    assert main(["analyze", str(kitti), "--dataset", "kitti", "--split", "train", "--out", str(out), "--quiet"]) == 0
    bank = LikelihoodBank.load(out)
    table = bank.to_pandas()
    assert table["sample_id"].tolist() == KITTI_SPLITS["train"]
    assert table["n_car"].tolist() == [1, 3, 2, 3] and (table["split"] == "train").all()
    assert bank.meta["source"]["name"] == "kitti" and bank.meta["source"]["split"] == "train"
    pkl = kitti.parent / "kitti_training_cluster_info.pkl"
    assert main(["export", str(out), "--format", "dd3d", "--out", str(pkl)]) == 0
    with open(pkl, "rb") as handle:
        info = pickle.load(handle)
    # The DD3D fork's own expression, for every training id.
    for sample_id in KITTI_SPLITS["train"]:
        fork = info[sample_id]["cluster_size"] / info[sample_id]["largest_cluster_size"]
        assert fork == pytest.approx(bank.likelihood(sample_id))
        assert set(info[sample_id]) == {"cluster_id", "cluster_size", "largest_cluster_size"}
        assert all(type(v) is int for v in info[sample_id].values())


# -- nuScenes ---------------------------------------------------------------------------
def test_nuscenes_mini_split_key_frames_and_metadata(nuscenes):
    train = create_source("nuscenes", nuscenes, version="v1.0-mini", split="mini_train").samples()
    assert len(train) == 6  # scene-0061 and scene-0553, three key frames each; sweeps excluded
    assert {s.metadata["scene"] for s in train} == {"scene-0061", "scene-0553"}
    assert all(len(s.sample_id) == 32 for s in train)
    assert all("/samples/CAM_FRONT/" in s.path.as_posix() and s.path.is_file() for s in train)
    val = create_source("nuscenes", nuscenes, version="v1.0-mini", split="mini_val").samples()
    assert len(val) == 3 and all(s.metadata["night"] and s.metadata["rain"] for s in val)
    assert val[0].metadata["location"] == "boston-seaport"
    tables = nuscenes / "v1.0-mini"
    tokens = {s["token"] for s in json.loads((tables / "sample.json").read_text())}
    assert {s.sample_id for s in train + val} <= tokens


def test_nuscenes_cameras_and_errors(nuscenes, tmp_path):
    both = create_source("nuscenes", nuscenes, version="v1.0-mini", split="all", cameras="CAM_FRONT,CAM_BACK").samples()
    assert len(both) == 9 and all(len(s.views) == 1 and "CAM_BACK" in s.views[0].name for s in both)
    with pytest.raises(ValueError, match="unknown nuScenes camera"):
        create_source("nuscenes", nuscenes, version="v1.0-mini", cameras=["CAM_TOP"])
    with pytest.raises(FileNotFoundError, match=r"expected the folder .*v1.0-trainval"):
        create_source("nuscenes", nuscenes)
    scenes = tmp_path / "scenes.txt"
    scenes.write_text("scene-0103\n# a comment\n")
    assert len(create_source("nuscenes", nuscenes, version="v1.0-mini", split_file=scenes).samples()) == 3


def test_nuscenes_devkit_scene_lists(tmp_path, monkeypatch):
    """The official lists are parsed from nuscenes-devkit's splits.py, never imported."""
    fake = tmp_path / "splits.py"
    fake.write_text("import os\nfrom nuscenes import NuScenes\n"
                    "train_detect = ['scene-0001', 'scene-0002']\ntrain_track = ['scene-0003', 'scene-0001']\n"
                    "train = list(sorted(set(train_detect + train_track)))\nval = ['scene-0003']\ntest = ['scene-0077']\n"
                    "mini_train = ['scene-0061']\nmini_val = ['scene-0103']\n")
    lists = devkit_splits(fake)
    assert lists["train"] == ["scene-0001", "scene-0002", "scene-0003"] and lists["test"] == ["scene-0077"]
    import importlib.util

    real = importlib.util.find_spec("nuscenes")
    if real is not None:
        official = devkit_splits()
        assert (len(official["train"]), len(official["val"]), len(official["test"])) == (700, 150, 150)
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None)
    with pytest.raises(FileNotFoundError, match="pip install --no-deps nuscenes-devkit"):
        devkit_splits()


def test_nuscenes_analyze_with_two_cameras(nuscenes, tmp_path):
    mean_out, concat_out = tmp_path / "mean", tmp_path / "concat"
    args = ["--dataset", "nuscenes", "--version", "v1.0-mini", "--split", "all", "--cameras", "CAM_FRONT,CAM_BACK", "--quiet"]
    assert main(["analyze", str(nuscenes), "--out", str(mean_out), *args]) == 0
    bank = LikelihoodBank.load(mean_out)
    assert len(bank) == 9 and bank.meta["model"]["view_combine"] == "mean"
    assert set(bank.to_pandas()["scene"]) == {"scene-0061", "scene-0103", "scene-0553"}
    assert main(["embed", str(nuscenes), "--out", str(concat_out), "--view-combine", "concat", "--export", str(tmp_path / "e.parquet"), *args]) == 0
    import pyarrow.parquet as pq

    assert pq.read_table(tmp_path / "e.parquet").schema.field("embedding").type.list_size == 2560
    # cluster from that embed folder finds each sample's two camera embeddings again
    assert main(["cluster", str(concat_out), "--out", str(tmp_path / "bank"), "--quiet"]) == 0
    assert len(LikelihoodBank.load(tmp_path / "bank")) == 9


# -- Waymo ------------------------------------------------------------------------------
def test_waymo_ids_cameras_and_stats(waymo):
    front = create_source("waymo", waymo).samples()
    assert len(front) == 6
    assert front[0].sample_id == "10017090168044687777_6380_000_6400_000_1550083467346370_1"
    assert {s.metadata["camera"] for s in front} == {"FRONT"}
    night = [s for s in front if s.metadata["time_of_day"] == "Night"]
    assert len(night) == 3 and all(s.metadata["weather"] == "sunny" for s in front)
    both = create_source("waymo", waymo, cameras=["FRONT", "SIDE_LEFT"]).samples()
    assert len(both) == 12 and {s.sample_id[-1] for s in both} == {"1", "4"}
    assert {s.member.row_group for s in both} == {0, 1, 2}
    assert len(create_source("waymo", waymo, split="val").samples()) == 3
    with pytest.raises(FileNotFoundError, match=r"expected the folder .*testing/camera_image"):
        create_source("waymo", waymo, split="testing")
    with pytest.raises(ValueError, match="unknown Waymo camera"):
        create_source("waymo", waymo, cameras="REAR")


def test_waymo_analyze_reads_row_groups(waymo, tmp_path, monkeypatch):
    import pyarrow.parquet as pq

    reads = []
    real = pq.ParquetFile.read_row_group

    def counting(self, i, columns=None, **kwargs):
        reads.append((i, tuple(columns or ())))
        return real(self, i, columns=columns, **kwargs)

    monkeypatch.setattr(pq.ParquetFile, "read_row_group", counting)
    out = tmp_path / "run"
    assert main(["analyze", str(waymo), "--dataset", "waymo", "--cameras", "FRONT,SIDE_LEFT", "--out", str(out),
                 "--workers", "0", "--quiet", "--no-report"]) == 0
    bank = LikelihoodBank.load(out)
    assert len(bank) == 12 and set(bank.to_pandas()["time_of_day"]) == {"Day", "Night"}
    image_reads = [r for r in reads if "[CameraImageComponent].image" in r[1]]
    assert len(image_reads) == 6  # each of the 2 x 3 row groups once, never a whole file
    # row_group/row say where each image sits (the report finds its thumbnails by them): they were
    # renamed source_row_group/source_row, with a warning, and the report's galleries lost the images.
    table = bank.to_pandas()
    assert not [c for c in table.columns if c.startswith("source_")]
    for _, entry in table.iterrows():
        keys = real(pq.ParquetFile(waymo / entry["path"]), int(entry["row_group"]),
                    columns=["key.segment_context_name", "key.frame_timestamp_micros", "key.camera_name"]).to_pylist()[int(entry["row"])]
        assert "_".join(str(v) for v in keys.values()) == entry["sample_id"]
    assert main(["explain", str(out), "--by", "time_of_day"]) == 0
    assert main(["embed", str(waymo), "--dataset", "waymo", "--out", str(tmp_path / "emb"), "--quiet"]) == 0
    assert main(["cluster", str(tmp_path / "emb"), "--out", str(tmp_path / "emb"), "--quiet"]) == 0
    assert len(LikelihoodBank.load(tmp_path / "emb")) == 6


# -- BDD100K ----------------------------------------------------------------------------
def test_bdd100k_ids_and_attributes(bdd):
    root, frames = bdd
    train = create_source("bdd100k", root).samples()
    assert [s.sample_id + ".jpg" for s in train] == sorted(f["name"] for f in frames["train"])
    by_id = {s.sample_id: s.metadata for s in train}
    night = frames["train"][0]["name"][:-4]
    assert by_id[night]["timeofday"] == "night" and by_id[night]["weather"] == "snowy"
    assert by_id[night]["n_car"] == 1 and by_id[frames["train"][1]["name"][:-4]]["n_car"] == 0  # labels: null
    assert len(create_source("bdd100k", root, split="val").samples()) == 2
    with pytest.raises(FileNotFoundError, match=r"expected the folder .*images/100k/test"):
        create_source("bdd100k", root, split="test")


def test_bdd100k_analyze_and_explain(bdd, tmp_path, capsys):
    root, _ = bdd
    out = tmp_path / "run"
    assert main(["analyze", str(root), "--dataset", "bdd100k", "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["explain", str(out), "--by", "timeofday", "--out", str(tmp_path / "e.csv")]) == 0
    printed = capsys.readouterr().out
    assert "night" in printed and "daytime" in printed
    table = pd.read_csv(tmp_path / "e.csv", index_col=0)
    assert table["samples"].sum() == 6
    np.testing.assert_allclose(table.drop(columns="samples").sum(axis=1), 1.0)
    assert main(["explain", str(out), "--by", "n_car"]) == 0
    assert main(["explain", str(out), "--by", "nope"]) == 2
    assert "metadata columns are" in capsys.readouterr().err


def test_dataset_flags_need_dataset(tmp_path, capsys):
    assert main(["analyze", str(tmp_path), "--out", str(tmp_path / "o"), "--split", "val"]) == 2
    assert "--split needs --dataset" in capsys.readouterr().err


def test_options_a_source_does_not_take_are_refused(kitti, tmp_path, capsys):
    with pytest.raises(ValueError, match=r"--cameras does not apply to the kitti source \(it takes --split, --split-file, --unit, --context-margin, --min-box-size\)"):
        create_source("kitti", kitti, cameras="CAM_FRONT")
    assert main(["analyze", str(kitti), "--dataset", "kitti", "--cameras", "CAM_FRONT", "--out", str(tmp_path / "o")]) == 2
    assert "--cameras does not apply to the kitti source" in capsys.readouterr().err
    assert not (tmp_path / "o" / "bank.parquet").exists()
    assert main(["analyze", str(tmp_path), "--allow-outside-root", "--out", str(tmp_path / "o")]) == 2
    assert "--allow-outside-root does not apply to the folder source" in capsys.readouterr().err


def test_bdd100k_2018_class_names_are_counted(tmp_path, photos):
    root, frames = make_bdd100k(tmp_path, photos)
    labels_2018 = root / "labels" / "bdd100k_labels_images_train.json"
    frames_2018 = [dict(f, labels=[{"category": c} for c in ("person", "bike", "motor", "car")]) for f in frames["train"]]
    labels_2018.write_text(json.dumps(frames_2018))
    (root / "labels" / "det_20" / "det_train.json").unlink()
    metadata = create_source("bdd100k", root).samples()[0].metadata
    assert (metadata["n_pedestrian"], metadata["n_bicycle"], metadata["n_motorcycle"], metadata["n_car"]) == (1, 1, 1, 1)


def test_waymo_camera_name_stored_as_text(tmp_path, photos):
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = make_waymo(tmp_path, photos)
    for path in (root / "training" / "camera_image").glob("*.parquet"):
        table = pq.read_table(path)
        names = {1: "FRONT", 4: "SIDE_LEFT"}
        text = pa.array([names.get(int(c), str(c)) for c in table["key.camera_name"].to_pylist()], pa.string())
        pq.write_table(table.set_column(table.schema.get_field_index("key.camera_name"), "key.camera_name", text), path,
                       row_group_size=4)
    samples = create_source("waymo", root, cameras=["FRONT", "SIDE_LEFT"]).samples()
    assert len(samples) == 12 and {s.sample_id[-1] for s in samples} == {"1", "4"}
    assert {s.metadata["camera"] for s in samples} == {"FRONT", "SIDE_LEFT"}
    # Where each image sits is typed columns, not a "file#g:r" path.
    assert all("#" not in s.relpath and isinstance(s.metadata["row_group"], int) for s in samples)
