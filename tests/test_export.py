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
    assert records[first] == {"likelihood": 2 / 3, "probability": 2 / 7, "cluster_id": -1, "cluster_size": 2, "largest_cluster_size": 3}
    with pytest.raises(ValueError, match="export format must be one of"):
        export_bank(bank, "xml", tmp_path / "b.xml")
    with pytest.raises(ValueError, match="needs the info pickle"):
        export_bank(bank, "bevformer", tmp_path / "b.pkl")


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
