import json

import numpy as np
import pandas as pd
import pytest

from datasetequity import LikelihoodBank, generalized_focal_weight
from datasetequity.bank import BANK_COLUMNS, BANK_FORMAT_VERSION


@pytest.fixture
def bank():
    ids = ["000001", "000002", "000003", "000004", "000005"]
    return LikelihoodBank.from_arrays(
        ids, labels=np.array([0, 0, 0, 1, -1]), paths=[f"img/{i}.png" for i in ids],
        coordinates=np.arange(15, dtype=float).reshape(5, 3), noise_policy="group",
        metadata=pd.DataFrame({"timeofday": ["day", "day", "day", "night", "night"]}),
    )


def test_columns_and_values(bank):
    table = bank.to_pandas()
    assert list(table.columns[: len(BANK_COLUMNS)]) == list(BANK_COLUMNS)
    assert table["cluster_size"].tolist() == [3, 3, 3, 1, 1]
    assert table["largest_cluster_size"].tolist() == [3] * 5
    np.testing.assert_allclose(table["likelihood"], [1, 1, 1, 1 / 3, 1 / 3])
    np.testing.assert_allclose(table["probability"], [0.6, 0.6, 0.6, 0.2, 0.2])
    assert table["timeofday"].tolist()[-1] == "night"
    assert table["z"].tolist() == [2.0, 5.0, 8.0, 11.0, 14.0]


def test_lookups(bank):
    assert bank.likelihood("000004") == pytest.approx(1 / 3)
    np.testing.assert_allclose(bank.likelihood(["000005", "000001"]), [1 / 3, 1.0])
    np.testing.assert_allclose(bank.weights(["000004"], eta=0.5, gamma=2), generalized_focal_weight([1 / 3], eta=0.5, gamma=2))
    assert "000001" in bank and "999999" not in bank and len(bank) == 5


def test_unknown_id_raises_naming_it(bank):
    with pytest.raises(KeyError, match="'999999' is not in the bank"):
        bank.likelihood(["000001", "999999"])
    np.testing.assert_allclose(bank.likelihood(["999999", "000004"], default=1.0), [1.0, 1 / 3])
    assert bank.weights("999999", eta=1, gamma=5, default=1.0) == 0.5
    with pytest.raises(ValueError, match="default likelihood must be in"):
        bank.likelihood("x", default=2.0)


def test_save_load_roundtrip(bank, tmp_path):
    bank.meta["parameters"] = {"eps": 1.5}
    bank.save(tmp_path)
    assert (tmp_path / "bank.parquet").is_file() and (tmp_path / "bank.json").is_file()
    for path in (tmp_path, tmp_path / "bank.parquet", tmp_path / "bank.json"):
        loaded = LikelihoodBank.load(path)
        pd.testing.assert_frame_equal(loaded.to_pandas(), bank.to_pandas(), check_dtype=False)
        assert loaded.meta["parameters"] == {"eps": 1.5}
        assert loaded.meta["format_version"] == BANK_FORMAT_VERSION
        assert loaded.meta["counts"] == {"samples": 5, "clusters": 2, "noise": 1}
    assert not list(tmp_path.glob(".*tmp"))


def test_cluster_table(bank):
    table = bank.cluster_table()
    assert table["cluster_id"].tolist() == [1, 0] and table["size"].tolist() == [1, 3]


def test_from_likelihoods():
    bank = LikelihoodBank.from_arrays(["a", "b"], likelihood=[0.2, 1.0])
    assert bank.likelihood("a") == 0.2


def test_load_errors(bank, tmp_path):
    with pytest.raises(FileNotFoundError, match="no likelihood bank"):
        LikelihoodBank.load(tmp_path / "missing")
    bank.save(tmp_path)
    meta = json.loads((tmp_path / "bank.json").read_text())
    meta["format_version"] = BANK_FORMAT_VERSION + 1
    (tmp_path / "bank.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="Upgrade datasetequity"):
        LikelihoodBank.load(tmp_path)
    (tmp_path / "bank.json").write_text("{not json")
    with pytest.raises(ValueError, match="is not valid JSON"):
        LikelihoodBank.load(tmp_path)
    (tmp_path / "bank.json").unlink()
    (tmp_path / "bank.parquet").write_bytes(b"PAR1garbage")
    with pytest.raises(ValueError, match="not a readable Parquet bank"):
        LikelihoodBank.load(tmp_path)


def test_bad_tables():
    good = LikelihoodBank.from_arrays(["a", "b"], labels=np.array([0, 0])).to_pandas()
    with pytest.raises(ValueError, match=r"lacks column\(s\) \['likelihood'\]"):
        LikelihoodBank(good.drop(columns="likelihood"))
    bad = good.copy()
    bad.loc[1, "likelihood"] = 1.7
    with pytest.raises(ValueError, match=r"likelihood must be in \[0, 1\], got 1.7 for sample 'b'"):
        LikelihoodBank(bad)
    with pytest.raises(ValueError, match="'a' appears more than once"):
        LikelihoodBank.from_arrays(["a", "a"], labels=np.array([0, 0]))
    with pytest.raises(ValueError, match="exactly one of labels= or likelihood="):
        LikelihoodBank.from_arrays(["a"])
