"""The FFT-interpolated t-SNE gradient, landmark t-SNE, and fast_hdbscan, against references."""

import numpy as np
import pytest
import torch
from sklearn.datasets import load_digits, make_blobs
from sklearn.metrics import adjusted_rand_score
from sklearn.neighbors import NearestNeighbors

from datasetequity import DatasetEquity
from datasetequity.clustering import cluster_points
from datasetequity.projection import DEFAULT_MAX_SAMPLES, PICTURE_MAX_SAMPLES, landmark_tsne, nearest_landmarks, pca, project, tsne
from datasetequity.projection.tsne_fft import _attractive_forces, exact_repulsive_forces, fft_tsne, repulsive_forces

openTSNE = pytest.importorskip("openTSNE")


@pytest.fixture(scope="module")
def digits():
    return load_digits().data.astype(np.float64)


@pytest.mark.parametrize("dims", [1, 2, 3])
@pytest.mark.parametrize("spread", [3.0, 8.0])
def test_interpolated_repulsion_matches_direct_sum(digits, dims, spread):
    coords = pca(digits, dims, 0).astype(np.float64)
    coords *= spread / coords.std()
    y = torch.tensor(coords)
    exact, z_exact = exact_repulsive_forces(y)
    forces, z, side = repulsive_forces(y.float())
    error = (forces.double() - exact).norm(dim=1) / exact.norm(dim=1).mean()
    # FIt-SNE-level accuracy (its defaults: 1 unit per interval, 3 nodes): Z within 2%, the
    # typical force within 3% of the mean force, the worst 1% within 15%.
    assert abs(float(z / z_exact) - 1) < 0.02
    assert float(error.median()) < 0.03
    assert float(error.quantile(0.99)) < 0.15
    assert side % 3 == 0


def test_gradient_convention_is_opentsnes(digits):
    """attraction - repulsion equals openTSNE's exact (theta=0) gradient for the same P."""
    from openTSNE.tsne import kl_divergence_bh

    x = digits[:400]
    affinities = openTSNE.affinity.PerplexityBasedNN(x, perplexity=30, random_state=0, verbose=False).P
    coords = pca(x, 3, 0).astype(np.float64) / 10
    _, reference = kl_divergence_bh(coords.copy(), affinities, dof=1, bh_params={"theta": 0.0})
    coo = affinities.tocoo()
    y = torch.tensor(coords)
    ours = _attractive_forces(y, torch.tensor(coo.row).long(), torch.tensor(coo.col).long(), torch.tensor(coo.data)) \
        - exact_repulsive_forces(y)[0]
    np.testing.assert_allclose(ours.numpy(), reference, rtol=1e-8, atol=1e-12)


def _knn_preserved(high, low, k=10):
    a = NearestNeighbors(n_neighbors=k + 1).fit(high).kneighbors(high, return_distance=False)[:, 1:]
    b = NearestNeighbors(n_neighbors=k + 1).fit(low).kneighbors(low, return_distance=False)[:, 1:]
    return float(np.mean([len(set(u) & set(v)) / k for u, v in zip(a, b)]))


def test_fft_tsne_matches_barnes_hut(digits):
    """Same affinities, start and schedule: KL within 5% and 10-NN preservation within 0.03 of openTSNE BH."""
    x = digits[:200]
    affinities = openTSNE.affinity.PerplexityBasedNN(x, perplexity=30, random_state=0, verbose=False)
    start = openTSNE.initialization.pca(x, n_components=3, random_state=0)
    coords, info = fft_tsne(x, 3, affinities=affinities.P, initialization=start, n_iter=50, early_exaggeration_iter=50, n_jobs=2)
    reference = openTSNE.TSNE(n_components=3, negative_gradient_method="bh", n_jobs=2, random_state=0, n_iter=50,
                              early_exaggeration_iter=50).fit(affinities=affinities, initialization=start.copy())
    assert info["kl_divergence"] == pytest.approx(reference.kl_divergence, rel=0.05)
    assert abs(_knn_preserved(x, coords) - _knn_preserved(x, np.asarray(reference))) < 0.03
    assert _knn_preserved(x, coords) > 0.5  # far above chance (10/199)


def test_fft_refuses_a_grid_it_cannot_afford():
    y = torch.linspace(0, 500, 300).reshape(100, 3)
    with pytest.raises(RuntimeError, match="opentsne"):
        repulsive_forces(y)


def test_fft_backend_through_tsne_records_what_it_did(digits):
    coords, used = tsne(digits[:40], 3, backend="fft", n_iter=5, seed=0)
    assert coords.shape == (40, 3) and np.isfinite(coords).all()
    assert used["tsne_backend"] == "fft" and used["device"] == "cpu" and used["kl_divergence"] > 0


def test_median_placement_keeps_a_point_in_its_majority_group():
    landmarks_space = np.array([[0.0], [0.1], [0.2], [10.0], [10.1]])
    landmark_coords = np.array([[0, 0], [0, 1], [1, 0], [50, 50], [51, 50]], dtype=np.float32)
    points = np.vstack([landmarks_space, [[4.0]]])  # 3 of its 5 neighbours are in the first group
    coords = nearest_landmarks(points, np.arange(5)).place(landmark_coords)
    np.testing.assert_array_equal(coords[:5], landmark_coords)
    assert np.all(coords[5] <= 1)  # inside the first group, not on a bridge at (25, 25)


def test_landmark_labels_spread_by_majority_of_nearest_landmarks():
    from datasetequity.projection import LandmarkLayout, nearest_landmarks

    layout = LandmarkLayout(landmarks=np.array([0, 1, 2, 3, 4]), others=np.array([5, 6, 7]),
                            nearest=np.array([[0, 1, 3, 2, 4], [3, 4, 0, 1, 2], [3, 0, 4, 1, 2]]))
    landmark_labels = np.array([7, 7, -1, 9, -1])
    labels = layout.spread_labels(landmark_labels)
    np.testing.assert_array_equal(labels[:5], landmark_labels)
    # Votes, nearest first. 5: 7 7 9 -1 -1, two each for 7 and -1: the nearer, 7.
    # 6: 9 -1 7 7 -1: -1 (2nd nearest) beats 7 (3rd). 7: 9 7 -1 7 -1: 7 (2nd) beats -1 (3rd).
    assert labels[5] == 7 and labels[6] == -1 and labels[7] == 7
    points = np.array([[0.0], [1.0], [10.0], [11.0], [0.4], [10.6]])
    found = nearest_landmarks(points, np.array([3, 0, 2, 1]), k=2)
    np.testing.assert_array_equal(found.landmarks, [0, 1, 2, 3])
    np.testing.assert_array_equal(found.nearest, [[0, 1], [3, 2]])
    np.testing.assert_array_equal(found.place(np.array([[0.0], [2.0], [20.0], [22.0]]))[4:], [[1.0], [21.0]])


def test_landmark_tsne_keeps_clusters_and_likelihoods():
    x, truth = make_blobs([600, 250, 100, 30], n_features=30, cluster_std=1.0, random_state=0)
    model = DatasetEquity(tsne_max_samples=300, seed=0).fit(x)
    assert model.params_["tsne_landmarks"] == 300
    assert adjusted_rand_score(truth, model.cluster_id_) > 0.8
    sizes = np.bincount(truth)
    rare = truth == 3
    assert model.likelihood_[rare].mean() < 0.2 < model.likelihood_[truth == 0].mean()
    again = DatasetEquity(tsne_max_samples=300, seed=0).fit(x)
    np.testing.assert_array_equal(model.coordinates_, again.coordinates_)
    assert model.cluster_size_.max() <= sizes.max() + 5


def test_default_landmarks_above_the_threshold_keep_rare_clusters_rare():
    # Above its landmark count the default embeds a subset; clusters of 3% and 2% of the data get
    # about 32 and 20 landmarks, and must still come out as their own, rare clusters. (The same
    # shares at DEFAULT_MAX_SAMPLES, 6,065 points, cost 90 s of t-SNE; PICTURE_MAX_SAMPLES, the
    # default's own count, tests the same mechanism in a tenth of that.)
    sizes = [600, 360, 180, 60, 40, 25]
    x, truth = make_blobs(sizes, n_features=50, cluster_std=1.0, center_box=(-8, 8), random_state=1)
    assert len(x) > PICTURE_MAX_SAMPLES
    model = DatasetEquity(seed=0, cluster="dbscan").fit(x)  # the default estimator: t-SNE draws the picture
    assert model.params_["tsne_landmarks"] == PICTURE_MAX_SAMPLES
    for group in (4, 5):
        ids, counts = np.unique(model.cluster_id_[truth == group], return_counts=True)
        mode = ids[counts.argmax()]
        assert counts.max() >= 0.9 * sizes[group]  # the group stays together...
        assert abs(int((model.cluster_id_ == mode).sum()) - sizes[group]) <= 2  # ...and alone
        assert np.median(model.likelihoods_["cluster"][truth == group]) < 0.1  # planted: 0.067 and 0.042
        assert np.median(model.likelihoods_["multiscale_groups"][truth == group]) < 0.5  # the default estimator: rare too
    assert np.median(model.likelihoods_["cluster"][truth == 0]) > 0.9
    assert np.median(model.likelihoods_["multiscale_groups"][truth == 0]) > 0.9
    assert adjusted_rand_score(truth, model.cluster_id_) > 0.7
    # When the clusters are the likelihood, t-SNE gets DEFAULT_MAX_SAMPLES landmarks.
    assert DatasetEquity(likelihood="cluster")._max_samples() == DatasetEquity(likelihood="combined")._max_samples() == DEFAULT_MAX_SAMPLES
    assert DatasetEquity(likelihood="density")._max_samples() == PICTURE_MAX_SAMPLES


def test_landmarks_off_and_small_data_embed_every_point(digits):
    x = digits[:80]
    projected = project(x, "tsne3d", tsne_max_samples=0)
    full, used = projected.points, projected.params
    assert "tsne_landmarks" not in used
    same = project(x, "tsne3d").points  # 80 < the default threshold
    np.testing.assert_array_equal(full, same)
    with pytest.raises(ValueError, match="max_samples"):
        landmark_tsne(x, 3, 10)
    with pytest.raises(ValueError, match="tsne_max_samples must be 0"):
        project(x, "tsne3d", tsne_max_samples=10)


@pytest.fixture(scope="module")
def blobs3d():
    x, _ = make_blobs(6000, centers=25, n_features=3, cluster_std=1.5, random_state=0)
    return x


def test_fast_hdbscan_finds_scikit_learns_clusters(blobs3d):
    pytest.importorskip("fast_hdbscan")
    fast = cluster_points(blobs3d, method="hdbscan", min_samples=5, hdbscan_backend="fast_hdbscan")
    slow = cluster_points(blobs3d, method="hdbscan", min_samples=5, hdbscan_backend="sklearn")
    assert fast.params["hdbscan_implementation"] == "fast_hdbscan"
    assert slow.params["hdbscan_implementation"] == "sklearn"
    assert adjusted_rand_score(slow.labels, fast.labels) > 0.99
    again = cluster_points(blobs3d, method="hdbscan", min_samples=5, hdbscan_backend="auto")
    np.testing.assert_array_equal(fast.labels, again.labels)


def test_missing_fast_hdbscan_names_the_extra(blobs3d, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "fast_hdbscan", None)
    with pytest.raises(ImportError, match=r"datasetequity\[hdbscan\]"):
        cluster_points(blobs3d[:100], method="hdbscan", hdbscan_backend="fast_hdbscan")
    assert cluster_points(blobs3d[:100], method="hdbscan").params["hdbscan_implementation"] == "sklearn"


def test_auto_keeps_scikit_learn_above_30_dimensions():
    x, _ = make_blobs(300, centers=3, n_features=40, random_state=0)
    assert cluster_points(x, method="hdbscan").params["hdbscan_implementation"] == "sklearn"


def test_tsne_dof_defaults_to_scikit_learns_and_is_passed_to_opentsne(digits):
    from datasetequity.projection import resolve_dof

    assert resolve_dof("auto", 3, "opentsne") == 2.0  # scikit-learn: max(1, n_components - 1)
    assert resolve_dof("auto", 2, "opentsne") == 1.0
    assert resolve_dof("auto", 3, "fft") == 1.0
    for bad, backend in ((0, "opentsne"), ("two", "opentsne"), (2, "fft"), (1, "sklearn")):
        with pytest.raises(ValueError, match="dof"):
            resolve_dof(bad, 3, backend)
    x = digits[:500]
    projected = project(x, "tsne3d", tsne_dof=1)
    heavy, used_heavy = projected.points, projected.params
    projected = project(x, "tsne3d")
    light, used_light = projected.points, projected.params
    assert (used_heavy["dof"], used_light["dof"]) == (1.0, 2.0)
    # The Cauchy kernel's heavier tails push groups further apart: a wider embedding.
    assert np.ptp(light, axis=0).max() < 0.8 * np.ptp(heavy, axis=0).max()
    with pytest.raises(ValueError, match="dof"):
        DatasetEquity(tsne_dof=-1).fit(x)


def test_tsne_theta_is_coarser_only_for_the_picture_and_reaches_both_libraries(digits, monkeypatch):
    x = digits[:400]
    seen = []
    original = openTSNE.TSNE.__init__

    def spy(self, *args, **kwargs):
        seen.append(kwargs["theta"])
        original(self, *args, **kwargs)

    monkeypatch.setattr(openTSNE.TSNE, "__init__", spy)
    # auto: Barnes-Hut's usual 0.5 where the clusters make the likelihood, 0.8 for the picture only
    picture = DatasetEquity(tsne_max_samples=200).fit(x)
    clusters = DatasetEquity(likelihood="cluster", tsne_max_samples=200).fit(x)
    chosen = DatasetEquity(tsne_max_samples=200, tsne_theta=0.3).fit(x)
    assert seen == [0.8, 0.5, 0.3]
    assert [m.params_["tsne_theta"] for m in (picture, clusters, chosen)] == [0.8, 0.5, 0.3]
    # scikit-learn's angle is the same knob: a coarser one moves the points
    coarse = project(x, "tsne3d", tsne_backend="sklearn", tsne_theta=0.8)
    fine = project(x, "tsne3d", tsne_backend="sklearn")
    assert (coarse.params["tsne_theta"], fine.params["tsne_theta"]) == (0.8, 0.5)
    assert not np.allclose(coarse.points, fine.points)
    # the fft gradient has no such angle: refused before any work, recorded nowhere on auto
    assert "tsne_theta" not in project(x[:60], "tsne3d", tsne_backend="fft").params
    for kwargs in ({"tsne_backend": "fft", "tsne_theta": 0.5}, {"tsne_theta": 0}, {"tsne_theta": 1.5}, {"tsne_theta": "fine"}):
        with pytest.raises(ValueError, match="tsne_theta"):
            DatasetEquity(**kwargs).fit(x)
