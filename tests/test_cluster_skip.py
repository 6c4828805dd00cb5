"""clusters="skip", and "auto" where nothing reads them (a plain fit, analyze --no-report, with a
likelihood not made from the clusters): no t-SNE and no clustering, with every other likelihood
exactly as a full fit gives it."""

from __future__ import annotations

import json
import pickle
import shutil

import numpy as np
import pandas as pd
import pytest
from sklearn.datasets import load_digits

from datasetequity import DatasetEquity, LikelihoodBank
from datasetequity.cli import main
from datasetequity.likelihood_estimators import LIKELIHOOD_ESTIMATORS, reads_clusters
from datasetequity.fit_options import resolve_clusters

NEIGHBOURHOOD = [name for name in LIKELIHOOD_ESTIMATORS if not reads_clusters(name)]


@pytest.fixture(scope="module")
def digits():
    data = load_digits()
    rows = np.random.default_rng(0).choice(len(data.data), 700, replace=False)
    return data.data[rows].astype(np.float32), data.target[rows]


@pytest.fixture(scope="module")
def fits(digits):
    X, _ = digits
    ids = [f"d{i}" for i in range(len(X))]
    full = DatasetEquity(seed=0, clusters="fit").fit(X, sample_ids=ids)
    skipped = DatasetEquity(seed=0, clusters="skip").fit(X, sample_ids=ids)
    return full, skipped


def test_a_plain_fit_at_the_defaults_runs_no_tsne_and_gives_the_same_likelihoods(fits, digits, monkeypatch):
    """The Python default does no work its output never reads: clusters="auto" with a likelihood not
    made from the clusters skips the t-SNE (a t-SNE here would fail the test), bit for bit as "skip"."""
    import datasetequity.projection as projection

    full, skipped = fits
    X, _ = digits

    def no_tsne(*args, **kwargs):
        raise AssertionError("a t-SNE ran where nothing reads it")

    monkeypatch.setattr(projection, "tsne", no_tsne)
    monkeypatch.setattr(projection, "landmark_tsne", no_tsne)
    auto = DatasetEquity(seed=0).fit(X, sample_ids=[f"d{i}" for i in range(len(X))])
    assert auto.params_["clusters"] == "skip" and "cluster" not in auto.timings_
    for name in NEIGHBOURHOOD:
        np.testing.assert_array_equal(auto.likelihoods_[name], full.likelihoods_[name], err_msg=name)
    # its bank is the skipped fit's: saving it runs no t-SNE either
    table = auto.to_bank().to_pandas()
    assert (table["cluster_id"] == -1).all() and table["cluster_size"].isna().all()
    monkeypatch.undo()
    # what the clusters make is fitted when first read, from the fitted PCA space: as clusters="fit" gives it
    np.testing.assert_array_equal(auto.labels_, full.labels_)
    np.testing.assert_array_equal(auto.coordinates_, full.coordinates_)
    np.testing.assert_array_equal(auto.cluster_id_, full.cluster_id_)
    assert auto.n_clusters_ == full.n_clusters_ and auto.eps_ == full.eps_
    assert list(auto.likelihoods_) == list(full.likelihoods_)
    for name, values in full.likelihoods_.items():
        np.testing.assert_array_equal(auto.likelihoods_[name], values, err_msg=name)
    np.testing.assert_array_equal(auto.likelihood_, full.likelihood_)
    assert auto.params_ == full.params_
    pd.testing.assert_frame_equal(auto.to_bank().to_pandas(), full.to_bank().to_pandas())
    # clusters="skip" said no: reading one is refused by name, with the way to have it
    for name in ("coordinates_", "labels_", "cluster_size_", "probability_", "n_clusters_"):
        with pytest.raises(AttributeError, match=f"{name} was not fitted.*clusters='fit'.*fit_predict"):
            getattr(skipped, name)
    assert not hasattr(skipped, "labels_") and (skipped.cluster_id_ == -1).all()


def test_a_default_fit_of_5000_embeddings_of_1280_features_runs_no_tsne(monkeypatch):
    """The issue's size: 5,000 EfficientNet-sized rows (digits, jittered, mapped to 1,280 features)."""
    import datasetequity.projection as projection

    def no_tsne(*args, **kwargs):
        raise AssertionError("a t-SNE ran where nothing reads it")

    monkeypatch.setattr(projection, "tsne", no_tsne)
    monkeypatch.setattr(projection, "landmark_tsne", no_tsne)
    rng = np.random.default_rng(0)
    digits = load_digits().data
    rows = digits[rng.integers(0, len(digits), 5000)] + rng.normal(0, 0.5, size=(5000, digits.shape[1]))
    X = (rows @ rng.normal(size=(digits.shape[1], 1280))).astype(np.float32)
    model = DatasetEquity().fit(X)
    assert model.params_["clusters"] == "skip" and model.likelihood_.shape == (5000,)
    assert 0 < model.likelihood_.min() and model.likelihood_.max() == 1.0


def test_fit_predict_and_a_cluster_likelihood_ask_for_the_clusters(digits):
    X, _ = digits
    X = X[:150]
    labels = DatasetEquity(seed=0, projection="pca").fit_predict(X)
    model = DatasetEquity(seed=0, projection="pca", clusters="fit").fit(X)
    np.testing.assert_array_equal(labels, model.labels_)
    assert DatasetEquity(seed=0, likelihood="cluster").fit(X).params_["clusters"] == "fit"
    # a refit that skips them forgets the previous fit's clusters
    model.set_params(clusters="skip").fit(X)
    with pytest.raises(AttributeError, match="labels_ was not fitted"):
        model.labels_


def test_skipping_the_clusters_leaves_every_other_likelihood_as_it_was(fits):
    full, skipped = fits
    assert sorted(skipped.likelihoods_) == sorted(NEIGHBOURHOOD)
    for name in NEIGHBOURHOOD:
        np.testing.assert_array_equal(skipped.likelihoods_[name], full.likelihoods_[name], err_msg=name)
    np.testing.assert_array_equal(skipped.likelihood_, full.likelihood_)
    np.testing.assert_array_equal(skipped.space_, full.space_)
    assert "cluster" not in skipped.timings_ and "cluster" in full.timings_
    assert not hasattr(skipped, "coordinates_") and not hasattr(skipped, "labels_")
    assert skipped.params_["clusters"] == "skip" and full.params_["clusters"] == "fit"
    assert "tsne" in skipped.params_ and "eps" not in skipped.params_


def test_the_bank_of_a_skipped_fit_has_empty_cluster_columns_and_no_cluster_likelihoods(fits):
    _, skipped = fits
    table = skipped.to_bank().to_pandas()
    assert (table["cluster_id"] == -1).all()
    assert table["cluster_size"].isna().all() and table["probability"].isna().all()
    assert table[["x", "y", "z"]].isna().all().all()
    assert not {"likelihood_cluster", "likelihood_combined"} & set(table.columns)
    assert skipped.to_bank().counts()["clusters"] == 0


def test_skip_is_refused_where_the_clusters_are_needed(digits):
    X, _ = digits
    with pytest.raises(ValueError, match="clusters='skip'.*'combined'"):
        DatasetEquity(clusters="skip", likelihood="combined").fit(X)
    with pytest.raises(ValueError, match="fit_predict returns cluster labels"):
        DatasetEquity(clusters="skip").fit_predict(X)
    with pytest.raises(ValueError, match="clusters must be one of"):
        DatasetEquity(clusters="never").fit(X)
    # auto fits them only for what reads them: a report, or a likelihood made from them
    assert resolve_clusters(DatasetEquity().get_params()) == "skip"
    assert resolve_clusters(DatasetEquity().get_params(), report=True) == "fit"
    assert resolve_clusters(DatasetEquity().get_params(), report=False) == "skip"
    assert resolve_clusters(DatasetEquity(likelihood="cluster").get_params(), report=False) == "fit"


def test_new_samples_are_placed_with_the_same_likelihoods(fits, digits):
    full, skipped = fits
    X, _ = digits
    new = X[:40] + np.random.default_rng(1).normal(0, 0.5, size=(40, X.shape[1])).astype(np.float32)
    placed_full, placed_skipped = full.place(new), skipped.place(new)
    for name in NEIGHBOURHOOD:
        np.testing.assert_array_equal(placed_skipped[f"likelihood_{name}"], placed_full[f"likelihood_{name}"], err_msg=name)
    np.testing.assert_array_equal(placed_skipped["nearest_id"], placed_full["nearest_id"])
    np.testing.assert_array_equal(placed_skipped["novel"], placed_full["novel"])
    assert (placed_skipped["cluster_id"] == -1).all() and placed_skipped[["x", "y", "z"]].isna().all().all()


def test_within_class_likelihoods_are_unchanged_by_fitting_each_class_without_its_clusters(digits):
    from datasetequity.object_likelihoods import class_likelihoods

    X, y = digits
    X, y = X[y < 4], y[y < 4]
    model = DatasetEquity(seed=0).fit(X)
    values, record = class_likelihoods(model, X, y.astype(str), model.likelihood_)
    expected = model.likelihood_.copy()
    for name in np.unique(y):  # each class fitted in full, t-SNE and clusters included, as before
        rows = np.flatnonzero(y == name)
        expected[rows] = DatasetEquity(seed=0, clusters="fit").fit(X[rows]).likelihood_
    np.testing.assert_array_equal(values, expected)
    assert len(record["measured"]) == 4


@pytest.fixture(scope="module")
def skipped_run(analyzed, sample_folder, tmp_path_factory):
    """analyze --no-report into a copy of the shared run: its embeddings are reused."""
    out = tmp_path_factory.mktemp("skip") / "run"
    shutil.copytree(analyzed.out, out)
    (out / "report.html").unlink(missing_ok=True)
    code = main(["analyze", str(sample_folder), "--out", str(out), "--no-report", "--quiet"])
    assert code == 0
    return out


def test_analyze_without_a_report_skips_them_and_says_so(skipped_run, analyzed, sample_folder, tmp_path, capsys):
    meta = json.loads((skipped_run / "bank.json").read_text())
    assert meta["parameters"]["clusters"] == "skip"
    bank = LikelihoodBank.load(skipped_run)
    shared = analyzed.bank.to_pandas().set_index("sample_id")
    table = bank.to_pandas().set_index("sample_id").loc[shared.index]
    for name in NEIGHBOURHOOD:  # the shared run drew its report: same embeddings, same likelihoods
        np.testing.assert_array_equal(table[f"likelihood_{name}"], shared[f"likelihood_{name}"], err_msg=name)
    assert not (skipped_run / "report.html").exists()
    # the summary says what was not fitted
    out = tmp_path / "again"
    shutil.copytree(skipped_run, out)
    assert main(["analyze", str(sample_folder), "--out", str(out), "--no-report"]) == 0
    assert "clusters           not fitted" in capsys.readouterr().out


def test_the_report_refuses_a_bank_without_clusters_and_says_how_to_get_them(skipped_run, tmp_path, capsys):
    assert main(["report", str(skipped_run), "--out", str(tmp_path / "r.html")]) == 2
    assert not (tmp_path / "r.html").exists()
    said = capsys.readouterr().err
    assert "--clusters fit" in said and "fitted without the t-SNE and the clusters" in said


def test_a_report_or_a_cluster_likelihood_fits_them_and_skip_with_a_report_is_refused(analyzed, sample_folder, tmp_path, capsys):
    out = tmp_path / "run"
    shutil.copytree(analyzed.out, out)
    assert main(["analyze", str(sample_folder), "--out", str(out), "--no-report", "--quiet", "--likelihood", "combined"]) == 0
    meta = json.loads((out / "bank.json").read_text())
    assert meta["parameters"]["clusters"] == "fit" and "likelihood_cluster" in LikelihoodBank.load(out).to_pandas()
    assert main(["analyze", str(sample_folder), "--out", str(out), "--clusters", "skip", "--quiet"]) == 2
    assert "--clusters skip fits no clusters" in capsys.readouterr().err


def test_score_and_the_dd3d_export_work_on_a_bank_without_clusters(skipped_run, sample_folder, tmp_path):
    new = tmp_path / "again"
    shutil.copytree(sample_folder, new)
    assert main(["score", str(skipped_run), str(new), "--out", str(tmp_path / "scored.parquet"), "--quiet"]) == 0
    scored = pd.read_parquet(tmp_path / "scored.parquet").set_index("sample_id")
    bank = LikelihoodBank.load(skipped_run).to_pandas().set_index("sample_id")
    # the training images scored again: each is its own nearest and keeps its fitted likelihood
    assert len(scored) == 45 and (scored["nearest_id"] == scored.index).all()
    np.testing.assert_allclose(scored["likelihood"], bank.loc[scored.index, "likelihood"])
    assert (scored["cluster_id"] == -1).all() and scored[["x", "y", "z"]].isna().all().all()
    assert main(["export", str(skipped_run), "--format", "dd3d", "--out", str(tmp_path / "info.pkl")]) == 0
    with open(tmp_path / "info.pkl", "rb") as handle:
        info = pickle.load(handle)
    table = LikelihoodBank.load(skipped_run).to_pandas().set_index("sample_id")
    for sid, entry in info.items():  # the forks' expression gives the bank's likelihood exactly
        assert entry["cluster_size"] / entry["largest_cluster_size"] == table.loc[sid, "likelihood"]
        assert entry["cluster_id"] == -1
