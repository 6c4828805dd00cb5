import shutil

import numpy as np
import pandas as pd
import pytest
from sklearn.datasets import make_blobs

from datasetequity import DatasetEquity, LikelihoodBank, analyze
from datasetequity.bank import BANK_COLUMNS
from datasetequity.embedding.efficientnet_lite import EfficientNetLite0

from conftest import write_photos


def test_analyze_writes_a_complete_bank(analyzed, sample_folder):
    bank = LikelihoodBank.load(analyzed.out)
    table = bank.to_pandas()
    assert list(table.columns[: len(BANK_COLUMNS)]) == list(BANK_COLUMNS)
    assert len(table) == 45 and analyzed.embedded == 45 and analyzed.errors == []
    assert table["sample_id"].tolist() == sorted(table["sample_id"])
    assert table["path"].iloc[0] == table["sample_id"].iloc[0] + ".jpg"
    assert (table["likelihood"] > 0).all() and table["likelihood"].max() == 1.0
    assert table[["x", "y", "z"]].notna().all().all()
    meta = bank.meta
    assert meta["parameters"]["projection"] == "tsne3d" and meta["parameters"]["eps_source"].startswith("auto")
    assert meta["model"]["model"] == "efficientnet-lite0" and meta["source"]["name"] == "folder"
    assert meta["versions"]["datasetequity"] and meta["created"]
    assert meta["counts"]["samples"] == 45
    for name in ("bank.parquet", "bank.json", "errors.csv"):
        assert (analyzed.out / name).is_file()


def test_planted_night_photos_are_found_rare(analyzed):
    from sklearn.metrics import roc_auc_score

    table = analyzed.bank.to_pandas()
    night = table["sample_id"].str.startswith("night/").to_numpy()
    # With the default settings (seed 0) two of the three night photos are the rarest
    # samples of the bank; the third joins the day cluster (benchmarks/results/defaults.md).
    rarest = table.nsmallest(2, "likelihood")["sample_id"]
    assert rarest.str.startswith("night/").all()
    assert roc_auc_score(night, 1 - table["likelihood"]) >= 0.75


def test_rerun_on_unchanged_folder_does_no_embedding_work(analyzed, sample_folder, monkeypatch, tmp_path):
    def refuse(*args, **kwargs):
        raise AssertionError("the network was built although every embedding is stored")

    monkeypatch.setattr(EfficientNetLite0, "_build", refuse)
    run = shutil.copytree(analyzed.out, tmp_path / "run")  # the shared run stays as it is
    again = analyze(sample_folder, run, progress=False, seed=0)
    assert again.embedded == 0 and again.reused == 45
    pd.testing.assert_frame_equal(again.bank.to_pandas(), analyzed.bank.to_pandas())


def test_grown_folder_embeds_only_new_images(sample_folder, tmp_path, china, flower):
    folder = tmp_path / "data"
    shutil.copytree(sample_folder, folder)
    out = tmp_path / "run"
    first = analyze(folder, out, progress=False)
    assert first.embedded == 45
    write_photos(folder / "added", flower, 4, seed=5)
    second = analyze(folder, out, progress=False)
    assert second.embedded == 4 and second.reused == 45 and len(second.bank) == 49
    (folder / "day" / "temple_00.jpg").unlink()
    (folder / "day" / "temple_01.jpg").write_bytes((folder / "flower" / "flower_00.jpg").read_bytes())
    third = analyze(folder, out, progress=False)
    # The changed file has the content of a stored one: reused, nothing embedded.
    assert third.embedded == 0 and len(third.bank) == 48


def test_same_seed_same_bank_and_other_seed_differs(sample_folder, analyzed, tmp_path):
    again = analyze(sample_folder, tmp_path / "again", progress=False, seed=0)
    pd.testing.assert_frame_equal(again.bank.to_pandas(), analyzed.bank.to_pandas())
    other = analyze(sample_folder, shutil.copytree(analyzed.out, tmp_path / "other"), progress=False, seed=1, projection="tsne3d")
    assert not np.allclose(other.bank.to_pandas()["x"], analyzed.bank.to_pandas()["x"])


def test_bad_images_are_skipped_and_recorded(sample_folder, tmp_path):
    folder = tmp_path / "data"
    shutil.copytree(sample_folder / "flower", folder / "flower")
    (folder / "broken.jpg").write_bytes(b"\xff\xd8\xff garbage")
    (folder / "empty.png").write_bytes(b"")
    result = analyze(folder, tmp_path / "run", progress=False)
    assert len(result.bank) == 12
    errors = pd.read_csv(tmp_path / "run" / "errors.csv")
    assert sorted(errors["sample_id"]) == ["broken", "empty"]
    assert errors.set_index("sample_id").loc["empty", "reason"].endswith("empty file (0 bytes)")
    assert result.bank.meta["skipped_inputs"] == 2


def test_estimator_matches_scikit_learn_dbscan_and_the_papers_formula():
    from sklearn.cluster import DBSCAN
    from sklearn.neighbors import NearestNeighbors

    X, _ = make_blobs([150, 40, 10], n_features=8, cluster_std=0.6, random_state=1)
    ids = [f"s{i}" for i in range(len(X))]
    # normalize_embeddings=False: the reference clusters X as it is
    model = DatasetEquity(projection="none", min_samples=5, cluster="dbscan", likelihood="cluster", normalize_embeddings=False).fit(X, sample_ids=ids)
    # eps: the 0.9 quantile of each point's distance to its 5th nearest (itself included).
    distances, _ = NearestNeighbors(n_neighbors=5).fit(X).kneighbors(X)
    assert model.eps_ == pytest.approx(np.quantile(distances[:, -1], 0.9), rel=1e-5)
    reference = DBSCAN(eps=model.eps_, min_samples=5).fit_predict(X)
    np.testing.assert_array_equal(model.labels_, reference)
    # eq. 3 by hand: a clustered sample's cluster size over the largest; noise counts 1 (singleton).
    sizes = np.where(reference >= 0, np.bincount(reference[reference >= 0])[np.maximum(reference, 0)], 1)
    np.testing.assert_allclose(model.likelihood_, sizes / sizes.max())
    np.testing.assert_allclose(model.probability_, sizes / len(X))
    weights = model.to_bank().weights(ids)  # eq. 4 at the default eta 0.1, gamma 8
    np.testing.assert_allclose(weights, (0.1 + (1 - sizes / sizes.max()) ** 8.0) / 1.1)


def test_fit_keeps_the_sample_ids_for_the_bank():
    X, _ = make_blobs([30, 10], n_features=4, random_state=0)
    ids = [f"frame_{i:03d}" for i in range(len(X))]
    bank = DatasetEquity(projection="none", eps=3.0).fit(X, sample_ids=ids).to_bank()
    assert bank.sample_ids == ids
    # The second argument is scikit-learn's y and is ignored (its one release as the ids is over):
    # a bank without ids is refused, never keyed by row numbers.
    with pytest.raises(ValueError, match="no sample ids"):
        DatasetEquity(projection="none", eps=3.0).fit(X, ids).to_bank()
    with pytest.raises(ValueError, match="no sample ids"):
        DatasetEquity(projection="none", eps=3.0).fit(X).to_bank()


def _sklearn_checks():
    from sklearn.utils.estimator_checks import parametrize_with_checks

    # No check is expected to fail: an entry here would need its reason, and none is needed. The
    # defaults themselves (t-SNE in 3-D on inputs of 1 and 2 features too), and the cluster likelihood.
    return parametrize_with_checks([DatasetEquity(), DatasetEquity(projection="pca", likelihood="cluster")],
                                   expected_failed_checks=lambda e: {})


@_sklearn_checks()
def test_scikit_learn_estimator_checks(estimator, check):
    check(estimator)


def test_estimator_is_a_scikit_learn_estimator():
    from sklearn.base import clone

    model = DatasetEquity(eps=2.0, noise_policy="group")
    assert clone(model).get_params() == model.get_params()
    assert model.get_params()["noise_policy"] == "group" and "eps" in model.get_params()
    X, _ = make_blobs([40, 20], n_features=4, random_state=0)
    labels = DatasetEquity(projection="none", eps=2.0, normalize_embeddings=False).fit_predict(X)  # eps in X's own units
    assert labels.shape == (60,) and set(labels.tolist()) >= {0, 1}


def test_place_puts_new_samples_in_their_clusters_without_refitting(tmp_path):
    X, truth = make_blobs([120, 40, 12], n_features=16, cluster_std=0.4, random_state=3)
    ids = [str(i) for i in range(len(X))]
    model = DatasetEquity(seed=0, likelihood="cluster").fit(X, sample_ids=ids)
    new = X[[0, 130, 165]] + 0.01
    table = model.place(new, sample_ids=["a", "b", "c"])
    assert table["cluster_id"].tolist() == model.cluster_id_[[0, 130, 165]].tolist()
    np.testing.assert_allclose(table["likelihood"], model.likelihood_[[0, 130, 165]])
    assert table["nearest_id"].tolist() == ["0", "130", "165"] and not table["novel"].any()
    # Coordinates: the median of the neighbours' t-SNE coordinates, so near the sample's own.
    assert np.linalg.norm(table[["x", "y", "z"]].to_numpy()[0] - model.coordinates_[0]) < 3.0
    assert model.place(X[:1] + 50.0)["novel"].tolist() == [True]
    # What is saved beside the bank is enough to place again, identically, in a new process.
    model.to_bank().save(tmp_path, fitted=model.fitted_arrays())
    loaded = DatasetEquity.load(tmp_path / "bank.parquet")
    pd.testing.assert_frame_equal(loaded.place(new, sample_ids=["a", "b", "c"]), table)


def test_estimator_bad_arguments():
    X = np.random.default_rng(0).normal(size=(20, 4))
    for kwargs, match in [
        ({"projection": "umap"}, "projection must be one of"),
        ({"cluster": "kmeans"}, "cluster must be one of"),
        ({"noise_policy": "drop"}, "noise_policy must be one of"),
        ({"min_samples": 0}, "min_samples must be an integer >= 1"),
        ({"perplexity": -1}, "perplexity must be a finite number > 0"),
        ({"eps": -1.0}, "eps must be a finite number > 0"),
        ({"eps_quantile": 5}, r"eps_quantile must be a number in \(0, 1\]"),
        ({"tsne_dof": float("inf")}, "dof must be"),
    ]:
        with pytest.raises(ValueError, match=match):
            DatasetEquity(**kwargs).fit(X)
    with pytest.raises(ValueError, match="Expected 20 sample ids"):
        DatasetEquity().fit(X, sample_ids=["a"])


def test_analyze_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        analyze(tmp_path / "nowhere", tmp_path / "out", progress=False)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no images found"):
        analyze(tmp_path / "empty", tmp_path / "out", progress=False)


from hypothesis import given, settings
from hypothesis import strategies as st


@settings(max_examples=8, deadline=None)
@given(st.integers(0, 2**16), st.integers(8, 40), st.sampled_from(["tsne3d", "tsne2d", "pca"]))
def test_property_same_seed_same_bank(seed, n, projection):
    X = np.random.default_rng(seed).normal(size=(n, 12))
    ids = [f"s{i}" for i in range(n)]
    first = DatasetEquity(projection=projection, seed=seed).fit(X, sample_ids=ids).to_bank().to_pandas()
    second = DatasetEquity(projection=projection, seed=seed).fit(X, sample_ids=ids).to_bank().to_pandas()
    pd.testing.assert_frame_equal(first, second)
    assert (first["likelihood"] > 0).all() and first["likelihood"].max() == 1.0


def test_a_fit_scans_its_input_once(monkeypatch):
    """check_embeddings' finite scan runs once per array a fit is given, not once per stage."""
    import datasetequity._validation as validation

    scanned = []
    real_scan = validation.finite_rows

    def counting_scan(array):
        scanned.append(array.shape)
        return real_scan(array)

    X, _ = make_blobs([60, 20], n_features=12, random_state=0)
    monkeypatch.setattr(validation, "finite_rows", counting_scan)
    DatasetEquity(projection="pca", likelihood="cluster").fit(X)
    monkeypatch.undo()
    assert scanned.count(X.shape) == 1, scanned  # the input, at the boundary
    assert len(scanned) == 2, scanned  # and the projected points, once, where the clustering takes them
    # outside a fit every call checks: a NaN put in after one fit is refused by the next
    X[3, 2] = np.nan
    with pytest.raises(ValueError, match="must be finite; 1 row"):
        DatasetEquity(projection="pca").fit(X)
