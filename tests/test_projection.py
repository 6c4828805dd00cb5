import numpy as np
import openTSNE
import pytest
from sklearn.datasets import make_blobs
from sklearn.decomposition import PCA

from datasetequity import project
from datasetequity.projection import default_perplexity


@pytest.fixture(scope="module")
def blobs():
    X, y = make_blobs(200, n_features=64, centers=4, random_state=0)
    return X, y


def test_tsne3d_is_pca_then_opentsne_with_pca_init(blobs):
    X, _ = blobs
    projected = project(X, "tsne3d", seed=7, n_jobs=2, normalize=False)  # the reference sees X itself
    ours, params = projected.points, projected.params
    reduced = PCA(n_components=50, svd_solver="full", random_state=7).fit_transform(X).astype(np.float32)
    reference = openTSNE.TSNE(
        n_components=3, perplexity=30.0, initialization="pca", negative_gradient_method="bh",
        n_iter=750, n_jobs=2, random_state=7, verbose=False, dof=2,  # scikit-learn's dof in 3-D
    ).fit(reduced.astype(np.float64))
    assert ours.shape == (200, 3)
    np.testing.assert_allclose(ours, np.asarray(reference), rtol=1e-4, atol=1e-3)
    assert params["pca_components"] == 50 and params["negative_gradient_method"] == "bh"
    assert params["initialization"] == "pca" and params["dof"] == 2.0


def test_same_seed_same_points(blobs):
    X, _ = blobs
    projected = project(X, "tsne3d", seed=3)
    a, _ = projected.points, projected.params
    projected = project(X, "tsne3d", seed=3)
    b, _ = projected.points, projected.params
    np.testing.assert_array_equal(a, b)


def test_tsne_separates_blobs(blobs):
    from sklearn.metrics import adjusted_rand_score

    from datasetequity import cluster_points

    X, y = blobs
    for method in ("tsne3d", "tsne2d"):
        projected = project(X, method, seed=0)
        points, _ = projected.points, projected.params
        assert points.shape[1] == (3 if method == "tsne3d" else 2)
        labels = cluster_points(points, min_samples=5).labels
        assert adjusted_rand_score(y[labels >= 0], labels[labels >= 0]) > 0.95


def test_sklearn_backend(blobs):
    X, _ = blobs
    projected = project(X[:80], "tsne3d", tsne_backend="sklearn", seed=0)
    points, params = projected.points, projected.params
    assert points.shape == (80, 3) and params["tsne_backend"] == "sklearn"


def test_pca_and_none(blobs):
    X, _ = blobs
    points = project(X, "pca", normalize=False).points
    assert points.shape == (200, 3)
    reference = PCA(n_components=3, svd_solver="full").fit_transform(X)
    # PCA components are defined up to sign.
    np.testing.assert_allclose(np.abs(points), np.abs(reference), rtol=1e-3, atol=1e-3)
    projected = project(X, "none", normalize=False)
    raw, _ = projected.points, projected.params
    np.testing.assert_allclose(raw, X.astype(np.float32))
    # The default divides each row by its norm, as DatasetEquity does.
    np.testing.assert_allclose(project(X, "none").points, X / np.linalg.norm(X, axis=1, keepdims=True), rtol=1e-5)


def test_pca_components_capped_by_n_and_dims():
    X = np.random.default_rng(0).normal(size=(12, 30))
    projected = project(X, "tsne3d", pca_components=50)
    _, params = projected.points, projected.params
    assert params["pca_components"] == 12
    assert params["perplexity"] == pytest.approx(11 / 3)


def test_tiny_inputs():
    projected = project(np.ones((1, 8)), "tsne3d")
    one, _ = projected.points, projected.params
    assert one.shape == (1, 3)
    projected = project(np.eye(3), "tsne3d")
    three, params = projected.points, projected.params
    assert three.shape == (3, 3) and "skipped" in params
    projected = project(np.random.default_rng(0).normal(size=(5, 4)), "tsne3d")
    five, _ = projected.points, projected.params
    assert five.shape == (5, 3) and np.isfinite(five).all()


def test_default_perplexity():
    assert default_perplexity(1000) == 30.0
    assert default_perplexity(31) == 10.0
    assert default_perplexity(2) == 1.0


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"method": "umap"}, ValueError, "projection must be one of"),
        ({"pca_components": 0}, ValueError, "pca_components must be an integer >= 1"),
        ({"tsne_backend": "cuml"}, ValueError, "t-SNE backend must be one of"),
        ({"tsne_backend": "fft"}, ValueError, "fft t-SNE backend was removed"),
    ],
)
def test_bad_arguments(blobs, kwargs, error, match):
    with pytest.raises(error, match=match):
        project(blobs[0][:20], **kwargs)


def test_bad_embeddings():
    with pytest.raises(ValueError, match="Expected 2D embeddings"):
        project(np.zeros((2, 3, 4)))
    with pytest.raises(ValueError, match="at least one sample"):
        project(np.zeros((0, 4)))
    with pytest.raises(ValueError, match="must be finite; 1 row"):
        project(np.array([[1.0, np.inf], [0.0, 0.0]]))


def test_large_inputs_take_pca_from_the_covariance_equal_to_scikit_learn(tmp_path, monkeypatch):
    # Above GRAM_MIN_VALUES PCA is read in blocks from a (memory-mapped) matrix; it must equal
    # scikit-learn's exact PCA, signs included, so that a bank does not change with the input size.
    from sklearn.datasets import load_digits

    import importlib

    pca_module = importlib.import_module("datasetequity.projection.pca")

    X = load_digits().data.astype(np.float32)
    exact_fit, exact = pca_module.fit_pca(X, 10)
    assert PCA(10, svd_solver="full").fit(X).components_ == pytest.approx(exact_fit.components, abs=1e-5)
    np.save(tmp_path / "x.npy", X)
    mapped = np.load(tmp_path / "x.npy", mmap_mode="r")
    monkeypatch.setattr(pca_module, "GRAM_MIN_VALUES", 0)
    monkeypatch.setattr(pca_module, "_BLOCK", 500)  # several blocks, the last one short
    gram_fit, gram = pca_module.fit_pca(mapped, 10)
    assert np.abs(gram_fit.components - exact_fit.components).max() < 1e-4
    assert np.abs(gram - exact).max() < 1e-3 * np.abs(exact).max()
