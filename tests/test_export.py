import json
import pickle

import numpy as np
import pandas as pd
import pytest

from datasetequity import LikelihoodBank
from datasetequity.cli import main
from datasetequity.export import export_bank, import_authors_pickle


@pytest.fixture
def bank(tmp_path):
    tokens = [f"{i:032x}" for i in range(1, 8)]
    bank = LikelihoodBank.from_arrays(tokens, labels=np.array([0, 0, 0, 1, 1, -1, -1]), noise_policy="group")
    bank.save(tmp_path / "bank")
    return bank


def test_bevformer_export_read_back_like_the_fork(bank, tmp_path):
    infos = [{"token": t, "cams": {"CAM_FRONT": {"data_path": f"./data/nuscenes/samples/CAM_FRONT/{t}.jpg"}}} for t in bank.sample_ids]
    infos.append({"token": "f" * 32, "cams": {}})  # a val/test info: not in the training bank
    with open(tmp_path / "nuscenes_infos_train.pkl", "wb") as handle:
        pickle.dump({"infos": infos, "metadata": {"version": "v1.0-trainval"}}, handle)
    out = tmp_path / "nuscenes_infos_train_equity.pkl"
    assert main(["export", str(tmp_path / "bank"), "--format", "bevformer", "--infos", str(tmp_path / "nuscenes_infos_train.pkl"),
                 "--out", str(out), "--trust-pickle"]) == 0
    with open(out, "rb") as handle:
        data = pickle.load(handle)
    assert data["metadata"] == {"version": "v1.0-trainval"} and len(data["infos"]) == 8
    for info in data["infos"]:
        # The BEVFormer fork's expression, with its fallback of 1.0.
        if "cluster_info" in info:
            fork = info["cluster_info"]["cluster_size"] / info["cluster_info"]["largest_cluster_size"]
            assert fork == pytest.approx(bank.likelihood(info["token"]))
        else:
            assert info["token"] == "f" * 32
    assert data["infos"][0]["cams"]["CAM_FRONT"]["data_path"].endswith(".jpg")  # the rest is untouched


def test_pickles_are_never_read_without_trust(bank, tmp_path, capsys):
    evil = tmp_path / "infos.pkl"
    evil.write_bytes(b"not even a pickle")
    assert main(["export", str(tmp_path / "bank"), "--format", "bevformer", "--infos", str(evil), "--out", str(tmp_path / "x.pkl")]) == 2
    assert "refusing to open the pickle" in capsys.readouterr().err
    assert main(["import-pkl", str(evil), "--out", str(tmp_path / "imp")]) == 2
    assert "--trust-pickle" in capsys.readouterr().err


def test_table_exports(bank, tmp_path):
    export_bank(bank, "csv", tmp_path / "b.csv")
    export_bank(bank, "parquet", tmp_path / "b.parquet")
    export_bank(bank, "json", tmp_path / "b.json")
    csv = pd.read_csv(tmp_path / "b.csv", dtype={"sample_id": str})
    np.testing.assert_allclose(csv["likelihood"], bank.to_pandas()["likelihood"])
    assert pd.read_parquet(tmp_path / "b.parquet")["sample_id"].tolist() == bank.sample_ids
    records = json.loads((tmp_path / "b.json").read_text())
    first = bank.sample_ids[5]
    weight = (0.1 + (1 - 2 / 3) ** 8) / 1.1  # the paper's eq. 4 at the shipped eta 0.1, gamma 8
    assert records[first] == pytest.approx({"likelihood": 2 / 3, "weight": weight, "probability": 2 / 7, "cluster_id": -1,
                                            "cluster_size": 2, "largest_cluster_size": 3})
    # every tabular export carries the weight, at the shipped defaults or the eta and gamma given
    table = bank.to_pandas()
    expected = (0.1 + (1 - table["likelihood"]) ** 8) / 1.1
    np.testing.assert_allclose(csv["weight"], expected)
    parquet = pd.read_parquet(tmp_path / "b.parquet")
    np.testing.assert_allclose(parquet["weight"], expected)
    assert list(parquet.columns) == [*table.columns, "weight"]
    export_bank(bank, "csv", tmp_path / "paper.csv", eta=1.0, gamma=5.0)
    np.testing.assert_allclose(pd.read_csv(tmp_path / "paper.csv")["weight"], (1 + (1 - table["likelihood"]) ** 5) / 2)
    with pytest.raises(ValueError, match="export format must be one of"):
        export_bank(bank, "xml", tmp_path / "b.xml")
    with pytest.raises(ValueError, match="needs the info pickle"):
        export_bank(bank, "bevformer", tmp_path / "b.pkl")
    # an option the format does not take is refused by name, with the formats that take it
    with pytest.raises(TypeError, match=r"the dd3d export takes split_ids, split_file, folder, fill_missing, not eta \(the coco, csv, json, parquet exports\)"):
        export_bank(bank, "dd3d", tmp_path / "b.pkl", eta=0.5)
    with pytest.raises(TypeError, match=r"not infos \(the bevformer export\)"):
        export_bank(bank, "csv", tmp_path / "b.csv", infos=tmp_path / "infos.pkl")


def test_import_the_authors_pickle_round_trip(bank, tmp_path, capsys):
    export_bank(bank, "dd3d", tmp_path / "authors.pkl")
    assert main(["import-pkl", str(tmp_path / "authors.pkl"), "--out", str(tmp_path / "imported"), "--trust-pickle"]) == 0
    imported = LikelihoodBank.load(tmp_path / "imported")
    np.testing.assert_allclose(imported.likelihood(bank.sample_ids), bank.likelihood(bank.sample_ids))
    assert imported.to_pandas()["cluster_id"].tolist() == bank.to_pandas()["cluster_id"].tolist()
    with open(tmp_path / "bad.pkl", "wb") as handle:
        pickle.dump({"000001": {"cluster_id": 0, "cluster_size": 5, "largest_cluster_size": 3}}, handle)
    with pytest.raises(ValueError, match=r"'000001' has cluster_size 5 outside \[1, largest_cluster_size=3\]"):
        import_authors_pickle(tmp_path / "bad.pkl", trust_pickle=True)
    with open(tmp_path / "bad2.pkl", "wb") as handle:
        pickle.dump({"000001": {"size": 5}}, handle)
    with pytest.raises(ValueError, match="lacks integer 'cluster_id'"):
        import_authors_pickle(tmp_path / "bad2.pkl", trust_pickle=True)


def test_dd3d_export_covers_every_id_of_the_split(bank, tmp_path, capsys):
    # Two frames of the split were skipped (errors.csv): DD3D's loader would stop at them.
    (tmp_path / "bank" / "errors.csv").write_text("sample_id,path,stage,reason\n000009,a.png,decode,truncated\n000010,b.png,read,gone\n")
    out = tmp_path / "kitti_training_cluster_info.pkl"
    assert main(["export", str(tmp_path / "bank"), "--format", "dd3d", "--out", str(out)]) == 2
    assert "2 id(s) of the split are not in the bank" in capsys.readouterr().err and not out.exists()
    assert main(["export", str(tmp_path / "bank"), "--format", "dd3d", "--out", str(out), "--fill-missing", "common"]) == 0
    with open(out, "rb") as handle:
        info = pickle.load(handle)
    split = bank.sample_ids + ["000009", "000010"]
    # The fork's expression for every frame of the split: the bank's likelihood, 1.0 for the filled ones.
    for frame in split:
        fork = info[frame]["cluster_size"] / info[frame]["largest_cluster_size"]
        assert fork == pytest.approx(bank.likelihood(frame) if frame in bank else 1.0)
    # A split file names the split exactly.
    (tmp_path / "train.txt").write_text("\n".join(bank.sample_ids[:3] + ["000042"]) + "\n")
    assert main(["export", str(tmp_path / "bank"), "--format", "dd3d", "--out", str(out), "--split-file", str(tmp_path / "train.txt")]) == 2
    assert "'000042'" in capsys.readouterr().err


def test_pickles_load_under_numpy_1(bank, tmp_path):
    # The forks run numpy 1.x, which has no numpy._core: every global the pickle names must exist there.
    from datasetequity.export import pickle_globals

    infos = [{"token": t, "gt_boxes": np.zeros((2, 7), np.float32), "num_lidar_pts": np.int64(3), "ts": np.float64(1.5)}
             for t in bank.sample_ids]
    with open(tmp_path / "infos.pkl", "wb") as handle:
        pickle.dump({"infos": infos}, handle, protocol=4)
    assert any(m.startswith("numpy._core") for m, _ in pickle_globals((tmp_path / "infos.pkl").read_bytes()))
    export_bank(bank, "bevformer", tmp_path / "out.pkl", infos=tmp_path / "infos.pkl", trust_pickle=True)
    export_bank(bank, "dd3d", tmp_path / "dd3d.pkl")
    numpy1 = {("numpy.core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"), ("numpy", "ndarray"), ("numpy", "dtype")}
    for path in (tmp_path / "out.pkl", tmp_path / "dd3d.pkl"):
        data = path.read_bytes()
        assert data[:2] == b"\x80\x03"  # protocol 3: Python 3.8 reads it, and it has no frames
        found = set(pickle_globals(data))
        assert found <= numpy1 | {("builtins", n) for n in ("dict", "list")} | {("_codecs", "encode")}, found
    with open(tmp_path / "out.pkl", "rb") as handle:
        loaded = pickle.load(handle)  # numpy 2 still answers to numpy.core
    np.testing.assert_array_equal(loaded["infos"][0]["gt_boxes"], np.zeros((2, 7), np.float32))
    assert loaded["infos"][0]["num_lidar_pts"] == 3 and loaded["infos"][0]["cluster_info"]["cluster_size"] == 3


@pytest.mark.subprocess
def test_pickles_load_in_a_real_numpy_1_environment(bank, tmp_path):
    # .ci/run makes a venv with numpy 1.24 (the last release for Python 3.8, the forks' Python)
    # and names its interpreter here; numpy 1.24 cannot load numpy 2's own pickles.
    import os
    import subprocess

    python = os.environ.get("DATASETEQUITY_NUMPY1_PYTHON")
    if not python:
        pytest.skip("set DATASETEQUITY_NUMPY1_PYTHON to a Python with numpy 1.x (.ci/run does)")
    infos = [{"token": t, "gt_boxes": np.zeros((2, 7), np.float32), "n": np.int64(3)} for t in bank.sample_ids]
    with open(tmp_path / "infos.pkl", "wb") as handle:
        pickle.dump({"infos": infos}, handle)
    export_bank(bank, "bevformer", tmp_path / "bev.pkl", infos=tmp_path / "infos.pkl", trust_pickle=True)
    export_bank(bank, "dd3d", tmp_path / "dd3d.pkl")
    check = ("import pickle, sys, numpy; assert numpy.__version__.startswith('1.'); "
             "b = pickle.load(open(sys.argv[1], 'rb')); d = pickle.load(open(sys.argv[2], 'rb')); "
             "i = b['infos'][0]; print(numpy.__version__, i['gt_boxes'].shape, int(i['n']), i['cluster_info']['cluster_size'], len(d))")
    done = subprocess.run([python, "-c", check, str(tmp_path / "bev.pkl"), str(tmp_path / "dd3d.pkl")], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split()[1:] == ["(2,", "7)", "3", "3", "7"]
    # The check itself can fail: numpy 2's own pickle of the same infos does not load there.
    original = subprocess.run([python, "-c", "import pickle, sys; pickle.load(open(sys.argv[1], 'rb'))", str(tmp_path / "infos.pkl")],
                              capture_output=True, text=True)
    assert original.returncode != 0 and "numpy._core" in original.stderr


def test_the_dd3d_split_from_python_is_the_command_lines(bank, tmp_path):
    """export_bank(..., folder=) reads the skipped ids from the run's errors.csv as the CLI does,
    so the pickle a Python user writes covers the same split; without a folder, the bank's ids."""
    from datasetequity.export import dd3d_split_ids, export_bank

    (tmp_path / "bank" / "errors.csv").write_text("sample_id,path,stage,reason\n000009,a.png,decode,truncated\n")
    assert dd3d_split_ids(bank) == bank.sample_ids
    assert dd3d_split_ids(bank, tmp_path / "bank") == bank.sample_ids + ["000009"]
    with pytest.raises(ValueError, match="1 id\\(s\\) of the split are not in the bank"):
        export_bank(bank, "dd3d", tmp_path / "a.pkl", folder=tmp_path / "bank")
    export_bank(bank, "dd3d", tmp_path / "a.pkl", folder=tmp_path / "bank", fill_missing="common")
    with open(tmp_path / "a.pkl", "rb") as handle:
        assert set(pickle.load(handle)) == set(bank.sample_ids) | {"000009"}
    with pytest.raises(ValueError, match="split_ids or split_file, not both"):
        export_bank(bank, "dd3d", tmp_path / "b.pkl", split_ids=["x"], split_file=tmp_path / "t.txt")
