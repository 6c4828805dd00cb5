import shutil

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from datasetequity import LikelihoodBank, analyze
from datasetequity.cli import main
from datasetequity.score import bank_embeddings, knn_agreement, place_embeddings, score


@pytest.fixture(scope="module")
def scored_run(sample_folder, tmp_path_factory):
    out = tmp_path_factory.mktemp("score")
    analyze(sample_folder, out / "run", progress=False)
    return out / "run"


def test_training_images_scored_as_new_get_their_own_cluster_and_likelihood(scored_run, sample_folder, tmp_path):
    copy = tmp_path / "again"
    shutil.copytree(sample_folder, copy)
    table = score(scored_run, copy, tmp_path / "scores.parquet", progress=False)
    bank = LikelihoodBank.load(scored_run).to_pandas().set_index("sample_id")
    table = table.set_index("sample_id")
    assert len(table) == 45 and (table["nearest_id"] == table.index).all()
    assert (table["nn_distance"] < 1e-5).all() and not table["novel"].any()  # the same image, up to float round-off
    np.testing.assert_array_equal(table["cluster_id"], bank.loc[table.index, "cluster_id"])
    np.testing.assert_allclose(table["likelihood"], bank.loc[table.index, "likelihood"])
    # openTSNE's transform puts each point next to itself in the bank's own coordinates.
    shift = np.linalg.norm(table[["x", "y", "z"]].to_numpy() - bank.loc[table.index, ["x", "y", "z"]].to_numpy(), axis=1)
    spread = bank[["x", "y", "z"]].to_numpy().std()
    assert np.median(shift) < 0.5 * spread
    assert pd.read_parquet(tmp_path / "scores.parquet")["weight"].between(0.5, 1.0).all()
    # The bank's own errors.csv was not touched by scoring.
    assert (scored_run / "errors.csv").read_text().count("\n") == 1


def test_planted_novel_images_are_flagged(scored_run, tmp_path):
    from skimage import data

    novel = tmp_path / "novel"
    novel.mkdir()
    for name in ("astronaut", "coffee", "chelsea", "rocket"):
        Image.fromarray(getattr(data, name)()).convert("RGB").resize((320, 240)).save(novel / f"{name}.jpg")
    table = score(scored_run, novel, progress=False)
    assert table["novel"].all(), table[["sample_id", "nn_distance"]]
    assert table.attrs["novelty_threshold"] < table["nn_distance"].min()


def test_model_mismatch_and_banks_without_embeddings_are_refused(scored_run, tmp_path):
    with pytest.raises(ValueError, match="scoring with 'resnet101' would compare different spaces"):
        score(scored_run, tmp_path, model="resnet101", progress=False)
    other = LikelihoodBank.from_arrays(["a", "b"], labels=np.array([0, 0]))
    other.save(tmp_path / "plain")
    with pytest.raises(ValueError, match="records no embedding model"):
        score(tmp_path / "plain", tmp_path, progress=False)


def test_place_embeddings_on_blobs():
    from sklearn.datasets import make_blobs

    from datasetequity import DatasetEquity

    X, _ = make_blobs([60, 20], n_features=6, cluster_std=0.5, random_state=0)
    model = DatasetEquity(projection="none", eps=2.0, min_samples=3).fit(X)
    bank = model.to_bank()
    near = X[:3] + 0.01
    far = X[:1] + 100.0
    table = place_embeddings(bank, X, np.vstack([near, far]), coordinates=False)
    assert table["cluster_id"].tolist()[:3] == model.cluster_id_[:3].tolist()
    assert table["novel"].tolist() == [False, False, False, True]
    with pytest.raises(ValueError, match="new embeddings have 5 features"):
        place_embeddings(bank, X, np.zeros((1, 5)))
    with pytest.raises(ValueError, match="Expected 80 training embeddings"):
        place_embeddings(bank, X[:10], near)


def test_knn_agreement(scored_run, capsys):
    bank = LikelihoodBank.load(scored_run)
    groups = bank.to_pandas()["sample_id"].str.split("/").str[0]
    result = knn_agreement(bank_embeddings(bank, scored_run), groups, k=5)
    assert result["agreement"] > 0.9 and result["lift"] > 1.5
    shuffled = knn_agreement(bank_embeddings(bank, scored_run), groups.sample(frac=1, random_state=0).to_numpy(), k=5)
    assert shuffled["lift"] < result["lift"]


def test_score_and_quality_commands(scored_run, sample_folder, tmp_path, capsys):
    assert main(["score", str(scored_run), str(sample_folder / "night"), "--out", str(tmp_path / "s.parquet"), "--quiet"]) == 0
    assert len(pd.read_parquet(tmp_path / "s.parquet")) == 3
    assert main(["quality", str(scored_run), "--by", "fingerprint"]) == 0
    assert "agreement" in capsys.readouterr().out
