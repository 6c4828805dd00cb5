"""The neighbourhood likelihoods (density, multiscale, groups, multiscale_groups, combined):
formulas against brute force, what each finds, and how they travel through the bank, the
exports, score and the report."""

import pickle

import numpy as np
import pytest
from sklearn.datasets import make_blobs
from sklearn.metrics import roc_auc_score
from sklearn.neighbors import NearestNeighbors

from datasetequity import DatasetEquity, LikelihoodBank
from datasetequity.likelihood_estimators import LIKELIHOOD_ESTIMATORS
from datasetequity.likelihood_estimators import neighbourhood_likelihoods
from datasetequity.likelihood import density_likelihood, group_likelihood, multiscale_likelihood, mutual_groups
from datasetequity.knn import knn
from datasetequity.projection import pca


@pytest.fixture(scope="module")
def planted():
    """Three common blobs, one compact rare group of 12 and 8 scattered outliers."""
    rng = np.random.default_rng(0)
    common, _ = make_blobs([200, 150, 120], n_features=12, cluster_std=1.0, center_box=(-10, 10), random_state=3)
    compact = rng.normal(size=(12, 12)) * 0.1 + 25.0
    scattered = rng.uniform(-30, 30, size=(8, 12))
    X = np.vstack([common, compact, scattered]).astype(np.float32)
    kind = np.array(["common"] * len(common) + ["compact"] * 12 + ["scattered"] * 8)
    return X, kind


def test_density_likelihood_is_the_median_k_distance_over_its_own(planted):
    X, _ = planted
    distances, _ = NearestNeighbors(n_neighbors=11).fit(X).kneighbors(X)
    d10 = distances[:, 10]
    expected = np.minimum(1.0, np.median(d10) / d10)
    found = neighbourhood_likelihoods(X, density_k=10, backend="sklearn").density
    np.testing.assert_allclose(found, expected, rtol=1e-5)
    np.testing.assert_allclose(density_likelihood(distances[:, 1:], 10), expected, rtol=1e-6)


def test_multiscale_likelihood_is_the_lowest_k_distance_ratio_over_scales(planted):
    X, _ = planted
    n = len(X)
    full = np.linalg.norm(X[:, None] - X[None], axis=-1)
    np.fill_diagonal(full, np.inf)
    ordered = np.sort(full, axis=1)[:, : n - 1]
    found, used = multiscale_likelihood(ordered, scales=(0.02, 0.08))
    expected = np.ones(n)
    for q in (0.02, 0.08):
        d_k = ordered[:, max(5, round(q * n)) - 1]
        expected = np.minimum(expected, np.minimum(1.0, np.median(d_k) / d_k))
    np.testing.assert_allclose(found, expected)
    assert used["k"] == [max(5, round(0.02 * n)), max(5, round(0.08 * n))]
    through, _ = multiscale_likelihood(ordered[:, :60], ordered, scales=(0.02, 0.08))  # against a reference set
    np.testing.assert_allclose(through, expected)


def test_each_estimator_finds_what_it_should(planted):
    X, kind = planted
    model = DatasetEquity(projection="none", seed=0, clusters="fit").fit(X, sample_ids=[str(i) for i in range(len(X))])
    L = model.likelihoods_
    scattered, compact, rare = kind == "scattered", kind == "compact", kind != "common"
    # density finds the scattered outliers, and calls the compact group as common as anything
    assert roc_auc_score(scattered[~compact], 1 - L["density"][~compact]) > 0.99
    assert L["density"][compact].min() == 1.0
    # multiscale finds both kinds
    assert roc_auc_score(rare, 1 - L["multiscale"]) > 0.99
    assert L["multiscale"][rare].max() < L["multiscale"][~rare].min()
    np.testing.assert_array_equal(L["combined"], np.minimum(L["cluster"], L["multiscale"]))
    np.testing.assert_array_equal(L["multiscale_groups"], np.minimum(L["groups"], L["multiscale"]))
    # groups: the compact group of 12 is a mutual-neighbour group of its own, under 6% of the data
    np.testing.assert_allclose(L["groups"][compact], 12 / (0.06 * len(X)))
    assert (L["groups"][kind == "common"] == 1.0).all()
    for values in L.values():
        assert ((values > 0) & (values <= 1)).all() and values.max() == 1.0


def test_every_estimator_is_a_bank_column_and_the_chosen_one_is_the_likelihood(planted, tmp_path):
    X, _ = planted
    ids = [f"s{i}" for i in range(len(X))]
    model = DatasetEquity(projection="none", likelihood="multiscale", seed=0, clusters="fit").fit(X, sample_ids=ids)
    bank = model.to_bank()
    table = bank.to_pandas()
    for name in LIKELIHOOD_ESTIMATORS:
        np.testing.assert_array_equal(table[f"likelihood_{name}"], model.likelihoods_[name])
    np.testing.assert_array_equal(table["likelihood"], table["likelihood_multiscale"])
    np.testing.assert_array_equal(table["cluster_size"] / table["largest_cluster_size"], table["likelihood_cluster"])
    params = bank.meta["parameters"]
    assert params["likelihood"] == "multiscale" and params["likelihood_estimators"]["density"]["k"] == 10
    assert params["likelihood_estimators"]["knn_backend"] in ("faiss", "sklearn")
    # The forks' own expression gives the chosen likelihood, exactly.
    from datasetequity.export import export_bank

    bank.save(tmp_path / "bank")
    export_bank(bank, "dd3d", tmp_path / "dd3d.pkl")
    with open(tmp_path / "dd3d.pkl", "rb") as handle:
        info = pickle.load(handle)
    for sid, likelihood in zip(table["sample_id"], table["likelihood"]):
        assert info[sid]["cluster_size"] / info[sid]["largest_cluster_size"] == likelihood
        assert info[sid]["largest_cluster_size"] <= 2**62
    infos = [{"token": sid} for sid in ids]
    with open(tmp_path / "infos.pkl", "wb") as handle:
        pickle.dump({"infos": infos}, handle)
    export_bank(bank, "bevformer", tmp_path / "bev.pkl", infos=tmp_path / "infos.pkl", trust_pickle=True)
    with open(tmp_path / "bev.pkl", "rb") as handle:
        for entry, likelihood in zip(pickle.load(handle)["infos"], table["likelihood"]):
            assert entry["cluster_info"]["cluster_size"] / entry["cluster_info"]["largest_cluster_size"] == likelihood


def test_new_samples_get_every_likelihood_without_refitting(planted):
    X, kind = planted
    # normalize=False: "far" here is far in magnitude, which normalisation would take away
    model = DatasetEquity(projection="none", likelihood="combined", normalize_embeddings=False, seed=0).fit(X, sample_ids=[str(i) for i in range(len(X))])
    rng = np.random.default_rng(5)
    near_common = X[:5] + rng.normal(0, 0.05, (5, X.shape[1]))
    far = rng.uniform(40, 60, (3, X.shape[1]))
    table = model.place(np.vstack([near_common, far]).astype(np.float32))
    assert (table["likelihood_density"][:5] > 0.5).all() and (table["likelihood_density"][5:] < 0.2).all()
    assert (table["likelihood_multiscale"][5:] < table["likelihood_multiscale"][:5].min()).all()
    np.testing.assert_array_equal(table["likelihood"], table["likelihood_combined"])


def test_knn_backends_agree_with_scikit_learn(planted):
    pytest.importorskip("faiss", reason="faiss-cpu (the density extra) is not installed")
    X, _ = planted
    exact, index_exact, _ = knn(X, 10, backend="sklearn")
    flat, index_flat, used = knn(X, 10, backend="faiss")
    assert used == "faiss"
    np.testing.assert_allclose(flat, exact, rtol=1e-4, atol=1e-4)
    hnsw, _, _ = knn(X, 10, backend="faiss-hnsw")
    assert np.mean(np.abs(hnsw - exact) < 1e-3) > 0.95  # approximate, but close on 500 points


def test_report_shows_the_estimator_and_where_they_disagree(planted, tmp_path):
    from datasetequity.report import report_data

    X, _ = planted
    bank = DatasetEquity(projection="none", likelihood="multiscale", seed=0, clusters="fit").fit(X, sample_ids=[str(i) for i in range(len(X))]).to_bank()
    data = report_data(bank)
    assert data["estimators"]["chosen"] == "multiscale"
    assert data["estimators"]["computed"] == list(LIKELIHOOD_ESTIMATORS)
    groups = {(g["rare_by"], g["common_by"]) for g in data["estimators"]["groups"]}
    assert ("multiscale", "density") in groups  # the compact group: rare by multiscale, dense to density
    sample = next(g for g in data["estimators"]["groups"] if (g["rare_by"], g["common_by"]) == ("multiscale", "density"))
    assert set(sample["images"][0]["values"]) == set(LIKELIHOOD_ESTIMATORS)
    # an estimator and a lower-of that contains it never show as a disagreement
    assert not groups & {("multiscale", "combined"), ("multiscale", "multiscale_groups"), ("groups", "multiscale_groups")}


def test_cli_likelihood_flag(sample_folder, tmp_path):
    from datasetequity.cli import main

    assert main(["analyze", str(sample_folder), "--out", str(tmp_path / "r"), "--quiet", "--no-report", "--likelihood", "multiscale"]) == 0
    bank = LikelihoodBank.load(tmp_path / "r")
    assert bank.meta["parameters"]["likelihood"] == "multiscale"
    table = bank.to_pandas()
    np.testing.assert_array_equal(table["likelihood"], table["likelihood_multiscale"])
    scored = tmp_path / "s.parquet"
    assert main(["score", str(tmp_path / "r"), str(sample_folder / "night"), "--out", str(scored), "--quiet"]) == 0
    import pandas as pd

    scores = pd.read_parquet(scored).set_index("sample_id")
    np.testing.assert_array_equal(scores["likelihood"], scores["likelihood_multiscale"])


@pytest.mark.parametrize("backend", ["sklearn", "faiss"])
def test_copies_of_one_sample_get_one_likelihood(backend):
    # PCA's output for equal rows differed in the last bits (row order in BLAS blocks), and with
    # many copies the typical neighbour distance was that round-off: copies got 0.19-1.0.
    if backend == "faiss":
        pytest.importorskip("faiss", reason="faiss-cpu (the density extra) is not installed")
    X, _ = make_blobs([200, 100], n_features=1280, cluster_std=3.0, random_state=0)
    X = np.vstack([X, np.repeat(X[:1], 60, axis=0)]).astype(np.float32) + 5.0
    distances, _, _ = knn(X, 12, backend=backend)
    assert (distances[-60:, :12] == 0).all()  # 59 other copies, each at exactly 0
    model = DatasetEquity(projection="tsne3d", knn_backend=backend).fit(X)
    for name, values in model.likelihoods_.items():
        assert np.unique(np.append(values[-60:], values[0])).size == 1, name  # row 0: the original of the copies


def _components_by_union_find(indices: np.ndarray, k: int) -> np.ndarray:
    """Reference: join i and j when each is among the other's k nearest, by union-find."""
    parent = list(range(len(indices)))

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    near = [set(row[:k].tolist()) for row in indices]
    for i, row in enumerate(near):
        for j in row:
            if i in near[j]:
                parent[root(i)] = root(j)
    return np.array([root(i) for i in range(len(indices))])


def test_mutual_groups_are_the_components_of_the_mutual_neighbour_graph(planted):
    X, _ = planted
    distances, indices = NearestNeighbors(n_neighbors=11).fit(X).kneighbors(X)
    indices = indices[:, 1:]
    for k in (3, 10):
        found, expected = mutual_groups(indices, k), _components_by_union_find(indices, k)
        with_ties = mutual_groups(indices, k, distances[:, 1:])  # no ties among these points: the same graph
        assert len(set(zip(found.tolist(), with_ties.tolist()))) == len(set(found.tolist())) == len(set(with_ties.tolist()))
        # the same partition: each found label maps to one expected root and back
        pairs = set(zip(found.tolist(), expected.tolist()))
        assert len(pairs) == len(set(found.tolist())) == len(set(expected.tolist()))
    sizes = np.bincount(mutual_groups(indices, 10))[mutual_groups(indices, 10)]
    np.testing.assert_allclose(neighbourhood_likelihoods(X, backend="sklearn").groups, group_likelihood(sizes, len(X)))
    with pytest.raises(ValueError, match="neighbour indices"):
        mutual_groups(indices[:, :2], 3)


def test_group_likelihood_formula():
    sizes = np.array([0, 1, 4, 5, 15, 30, 31, 500])
    expected = [1.0, 1.0, 1.0, 5 / 30, 15 / 30, 1.0, 1.0, 1.0]
    np.testing.assert_allclose(group_likelihood(sizes, 500), expected)  # 6% of 500 = 30


def test_groups_find_a_compact_rare_style_that_distances_miss():
    """Raw pixels of scikit-learn's digits with 3% in the benchmark's night style (low contrast,
    lifted black level, noise): every night digit is close to every other and no farther from
    the common digits than they are from each other, so k-NN distances call them typical, but
    they are mutual nearest neighbours of each other only."""
    from sklearn.datasets import load_digits

    X, _ = load_digits(return_X_y=True)
    rng = np.random.default_rng(0)
    rare = rng.random(len(X)) < 0.03
    X = np.where(rare[:, None], np.clip(X * 0.25 + 2.0 + rng.normal(0, 0.6, X.shape), 0, 16), X).astype(np.float32)
    found = neighbourhood_likelihoods(pca(X, 50), backend="sklearn")  # the space analyze measures in
    assert roc_auc_score(rare, 1 - found.multiscale) < 0.8
    assert roc_auc_score(rare, 1 - found.groups) > 0.98
    assert roc_auc_score(rare, 1 - found.multiscale_groups) > 0.98
    assert np.mean(found.multiscale_groups[~rare] < 0.5) < 0.01  # and no false alarms among the common digits


def test_samples_outside_the_reference_set_join_the_groups_they_link_to(planted):
    X, kind = planted
    fitted = neighbourhood_likelihoods(X, reference_size=300, backend="sklearn", seed=1)
    reference = np.sort(np.random.default_rng(1).choice(len(X), size=300, replace=False))
    compact = np.flatnonzero(kind == "compact")
    in_reference = np.isin(compact, reference)
    assert in_reference.any() and (~in_reference).any()
    # a compact sample outside the reference set links to the compact references' group
    sizes = fitted.group_size[compact]
    assert (sizes == in_reference.sum()).all()
    # a new sample equal to a fitted one gets that sample's group
    placed = neighbourhood_likelihoods(X, reference_size=300, backend="sklearn", seed=1, queries=X[compact])
    np.testing.assert_array_equal(placed.group_size, sizes)
    # a new sample far from everything links to no group: the group term says nothing
    far = neighbourhood_likelihoods(X, reference_size=300, backend="sklearn", seed=1, queries=np.full((1, X.shape[1]), 90.0, np.float32))
    assert far.group_size[0] == 0 and far.groups[0] == 1.0 and far.multiscale[0] < 0.2


def test_normalised_estimator_ignores_an_embedding_s_scale(planted):
    X, _ = planted
    ids = [str(i) for i in range(len(X))]
    model = DatasetEquity(projection="tsne3d", seed=0).fit(X, sample_ids=ids)
    assert model.params_["normalize_embeddings"] is True and model.pca_.normalize
    scaled = DatasetEquity(projection="tsne3d", seed=0).fit(X * 7.5, sample_ids=ids)
    np.testing.assert_allclose(scaled.likelihoods_["multiscale_groups"], model.likelihoods_["multiscale_groups"], rtol=1e-4)
    # place() normalises new samples too: a fitted sample scaled is that sample
    table = model.place(X[:20] * 3.0)
    np.testing.assert_allclose(table["likelihood"], model.likelihood_[:20], rtol=1e-6)
    raw = DatasetEquity(projection="none", normalize_embeddings=False, seed=0).fit(X)
    assert raw.params_["normalize_embeddings"] is False
    np.testing.assert_array_equal(raw.space_, X)
    with pytest.raises(TypeError, match="normalize_embeddings"):
        DatasetEquity(normalize_embeddings="yes").fit(X)


def test_a_bank_older_than_an_estimator_gets_it_computed_on_load(planted, tmp_path):
    X, _ = planted
    model = DatasetEquity(projection="tsne3d", normalize_embeddings=False, seed=0, clusters="fit").fit(X, sample_ids=[f"s{i}" for i in range(len(X))])
    bank = model.to_bank()
    params = {k: v for k, v in bank.meta["parameters"].items() if k != "normalize_embeddings"}  # as banks before normalisation recorded
    old = LikelihoodBank(bank.to_pandas().drop(columns=["likelihood_groups", "likelihood_multiscale_groups"]),
                         {**bank.meta.to_dict(), "parameters": params})
    # and a fitted state of before it recorded its parameters
    old.save(tmp_path / "old", fitted={k: v for k, v in model.fitted_arrays().items() if k != "parameters"})
    loaded = DatasetEquity.load(tmp_path / "old")
    assert loaded.normalize_embeddings is False and loaded.pca_.normalize is False
    for name in LIKELIHOOD_ESTIMATORS:
        np.testing.assert_allclose(loaded.likelihoods_[name], model.likelihoods_[name], rtol=1e-6, err_msg=name)


def test_the_estimator_registry_is_the_one_list(planted, monkeypatch):
    # Every name, column, meaning and lower-of comes from estimators.ESTIMATORS; an entry added
    # there is computed without another edit: a lower-of by every_likelihood, a measured one (its
    # class: parameters, neighbours needed, what it reads) by the one neighbour search.
    from datasetequity import likelihood_estimators as estimators
    from datasetequity._registry import Registry
    from datasetequity.bank import ESTIMATOR_COLUMNS
    from datasetequity.likelihood_estimators import neighbourhood_likelihoods

    assert estimators.LIKELIHOOD_ESTIMATORS == tuple(estimators.ESTIMATORS)
    assert ESTIMATOR_COLUMNS == tuple(f"likelihood_{name}" for name in estimators.ESTIMATORS)
    for name, estimator in estimators.ESTIMATORS.items():
        assert estimator.meaning and all(part in estimators.ESTIMATORS for part in estimator.lower_of), name
    X, _ = planted
    neighbourhood = neighbourhood_likelihoods(X, seed=0)
    cluster = np.linspace(0.05, 1.0, len(neighbourhood.density))
    every = estimators.every_likelihood(cluster, neighbourhood)
    np.testing.assert_array_equal(every["multiscale_groups"], np.minimum(neighbourhood.multiscale, neighbourhood.groups))
    np.testing.assert_array_equal(every["combined"], np.minimum(cluster, neighbourhood.multiscale))

    class MeanDistance(estimators.NeighbourhoodEstimator):
        """A new measured estimator: the mean distance to the 4 nearest, against the median's."""

        name, meaning = "mean_distance", "the mean distance to the 4 nearest references, against the median sample's"

        def neighbours(self, n_reference):
            return 4

        def prepare(self, reference):
            typical = float(np.median(reference.distances[:, :4].mean(1)))
            return estimators.Measurement(lambda chunk: {self.name: np.minimum(1, typical / chunk.distances[:, :4].mean(1))}, {})

    added = Registry("likelihood estimator")  # the registry grown by two, through register
    for name, estimator in [*estimators.ESTIMATORS.items(), ("density_groups", estimators.LowerOf(
            "density_groups", ("density", "groups"), "the lower of density and groups")), ("mean_distance", MeanDistance())]:
        added.register(name, estimator)
    monkeypatch.setattr(estimators, "ESTIMATORS", added)
    from sklearn.neighbors import NearestNeighbors

    grown = neighbourhood_likelihoods(X, seed=0, backend="sklearn")
    mean = NearestNeighbors(n_neighbors=5).fit(X.astype(np.float32)).kneighbors()[0][:, :4].mean(1)
    np.testing.assert_allclose(grown.mean_distance, np.minimum(1, np.median(mean) / mean), rtol=1e-5)
    np.testing.assert_array_equal(grown.groups, neighbourhood_likelihoods(X, seed=0, backend="sklearn").groups)
    assert neighbourhood_likelihoods(X, seed=0, reference_size=300).mean_distance.shape == (len(X),)  # chunked, subset
    every = estimators.every_likelihood(cluster, neighbourhood_likelihoods(X, seed=0))
    assert list(every) == list(added) and MeanDistance().column == "likelihood_mean_distance"
    np.testing.assert_array_equal(every["density_groups"], np.minimum(neighbourhood.density, neighbourhood.groups))
    np.testing.assert_array_equal(every["multiscale_groups"], np.minimum(neighbourhood.multiscale, neighbourhood.groups))
    assert not estimators.reads_clusters("density_groups") and estimators.reads_clusters("combined")
