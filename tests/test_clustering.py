import numpy as np
import pytest
from sklearn.cluster import DBSCAN, HDBSCAN
from sklearn.datasets import make_blobs
from sklearn.neighbors import NearestNeighbors

from datasetequity import LikelihoodBank, auto_eps, cluster_likelihood, cluster_points
from datasetequity.clustering import k_distances


@pytest.fixture
def points3d():
    X, _ = make_blobs([120, 50, 15, 6], n_features=3, cluster_std=[1.0, 0.8, 0.5, 0.3], random_state=3)
    noise = np.random.default_rng(0).uniform(-15, 15, size=(9, 3))
    return np.vstack([X, noise])


def test_reference_dbscan_and_papers_likelihood(points3d):
    """Our labels, sizes and likelihoods equal scikit-learn DBSCAN + eq. 3 with noise grouped."""
    eps, min_samples = 1.2, 5
    ours = cluster_points(points3d, eps=eps, min_samples=min_samples)
    reference = DBSCAN(eps=eps, min_samples=min_samples).fit_predict(points3d)
    np.testing.assert_array_equal(ours.labels, reference)

    result = cluster_likelihood(ours.labels, noise_policy="group")
    # The authors' computation: label -1 is one more cluster; L = size / largest size.
    unique, counts = np.unique(reference, return_counts=True)
    size_of = dict(zip(unique.tolist(), counts.tolist()))
    expected_size = np.array([size_of[c] for c in reference])
    np.testing.assert_array_equal(result.cluster_size, expected_size)
    np.testing.assert_allclose(result.likelihood, expected_size / counts.max())
    np.testing.assert_allclose(result.probability, expected_size / len(reference))

    bank = LikelihoodBank.from_arrays([f"s{i}" for i in range(len(reference))], labels=ours.labels, noise_policy="group")
    np.testing.assert_allclose(bank.likelihood([f"s{i}" for i in range(len(reference))]), expected_size / counts.max())


def test_reference_hdbscan(points3d):
    ours = cluster_points(points3d, method="hdbscan", min_samples=5, min_cluster_size=5, hdbscan_backend="sklearn")
    reference = HDBSCAN(min_cluster_size=5, min_samples=5).fit_predict(points3d)
    np.testing.assert_array_equal(ours.labels, reference)
    assert ours.params["min_cluster_size"] == 5


def test_k_distance_is_the_core_point_radius(points3d):
    d = k_distances(points3d, 5)
    reference, _ = NearestNeighbors(n_neighbors=5).fit(points3d).kneighbors(points3d)
    np.testing.assert_allclose(d, reference[:, 4])
    # With eps just above a point's k-distance it is a core point (DBSCAN counts itself).
    eps = float(np.median(d)) * 1.0001
    core = np.zeros(len(points3d), bool)
    core[DBSCAN(eps=eps, min_samples=5).fit(points3d).core_sample_indices_] = True
    np.testing.assert_array_equal(core, d <= eps)


def test_auto_eps_default_is_the_90th_percentile(points3d):
    result = cluster_points(points3d, min_samples=5)
    assert result.params["eps_source"] == "auto:quantile" and result.params["eps_quantile"] == 0.9
    assert result.params["eps"] == pytest.approx(float(np.quantile(k_distances(points3d, 5), 0.9)))
    assert result.n_clusters >= 3
    knee = cluster_points(points3d, min_samples=5, eps_method="knee")
    assert knee.params["eps"] == auto_eps(points3d, 5, method="knee") and "eps_quantile" not in knee.params


def test_auto_eps_quantile_controls_core_share(points3d):
    result = cluster_points(points3d, min_samples=5, eps_method="quantile", eps_quantile=0.5)
    assert result.params["eps_source"] == "auto:quantile"
    eps = result.params["eps"]
    assert eps == pytest.approx(float(np.quantile(k_distances(points3d, 5), 0.5)))
    assert 0.45 <= np.mean(k_distances(points3d, 5) <= eps) <= 0.55
    assert result.n_clusters >= 3


def test_knee_eps_is_larger_than_median_on_heavy_tails(points3d):
    knee = auto_eps(points3d, 5, method="knee")
    median = auto_eps(points3d, 5, method="quantile", quantile=0.5)
    d = np.sort(k_distances(points3d, 5))
    assert d[0] <= knee <= d[-1]
    assert knee > median


def test_given_eps_is_recorded(points3d):
    result = cluster_points(points3d, eps=0.7, method="dbscan")
    assert result.params == {"min_samples": 5, "eps": 0.7, "eps_source": "given"}
    # With the default method, a given eps picks DBSCAN whatever the count (HDBSCAN would ignore it).
    assert cluster_points(np.tile(points3d, (3, 1)), eps=0.7).params["cluster_used"] == "dbscan"


def test_min_samples_above_n_is_capped_and_recorded():
    X = np.array([[0.0, 0.0], [0.0, 0.1], [0.1, 0.0]])
    result = cluster_points(X, eps=0.5, min_samples=10)
    assert result.params["min_samples"] == 3 and result.params["min_samples_requested"] == 10
    assert result.labels.tolist() == [0, 0, 0]


def test_duplicates_get_a_positive_eps():
    X = np.zeros((10, 3))
    assert auto_eps(X, 5) > 0
    assert cluster_points(X).labels.tolist() == [0] * 10


def test_single_sample_is_its_own_cluster():
    assert cluster_points(np.zeros((1, 3))).labels.tolist() == [0]


def test_all_noise_is_reported(points3d):
    result = cluster_points(points3d, eps=1e-6)
    assert result.n_clusters == 0 and result.noise_fraction == 1.0


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"method": "kmeans"}, ValueError, "clustering method must be one of"),
        ({"eps": -1.0}, ValueError, "eps must be a finite number > 0, got -1.0"),
        ({"eps": float("nan")}, ValueError, "eps must be a finite number > 0"),
        ({"min_samples": 0}, ValueError, "min_samples must be an integer >= 1, got 0"),
        ({"min_samples": 2.5}, TypeError, "min_samples must be an integer"),
        ({"eps_method": "elbow"}, ValueError, "eps method must be one of"),
        ({"eps_quantile": 0.0}, ValueError, r"eps quantile must be in \(0, 1\]"),
    ],
)
def test_bad_arguments(points3d, kwargs, error, match):
    with pytest.raises(error, match=match):
        cluster_points(points3d, **kwargs)


def test_bad_points():
    with pytest.raises(ValueError, match="Expected 2D points"):
        cluster_points(np.zeros(5))
    with pytest.raises(ValueError, match="must be finite; 1 row"):
        cluster_points(np.array([[0.0, 1.0], [np.nan, 0.0]]))


def test_dbscan_memory_is_estimated_and_refused_above_the_limit():
    from datasetequity.clustering import dbscan_memory_estimate

    X = np.random.default_rng(0).uniform(0, 10, size=(25_000, 3))
    mean, needed = dbscan_memory_estimate(X, 1.0)
    # Uniform density: the expected count is N * volume of the eps-ball / volume of the box.
    expected = 25_000 * (4 / 3 * np.pi) / 1000
    assert 0.8 * expected < mean < 1.05 * expected and needed > 25_000 * mean * 8
    with pytest.raises(MemoryError, match=r"would hold about .* GB of neighbourhoods .* above the limit"):
        cluster_points(X, eps=1.0, max_dbscan_bytes=1_000_000)
    result = cluster_points(X, eps=0.3, method="dbscan")
    assert result.params["dbscan_memory_estimate_bytes"] > 0


def test_auto_is_hdbscan_from_400_points_and_dbscan_below():
    from datasetequity.clustering import AUTO_HDBSCAN_FROM

    for n, expected in ((AUTO_HDBSCAN_FROM - 1, "dbscan"), (AUTO_HDBSCAN_FROM, "hdbscan")):
        X, _ = make_blobs(n, centers=4, n_features=3, cluster_std=0.4, random_state=1)
        auto = cluster_points(X, method="auto")
        explicit = cluster_points(X, method=expected)
        assert auto.params["cluster_used"] == expected
        np.testing.assert_array_equal(auto.labels, explicit.labels)
