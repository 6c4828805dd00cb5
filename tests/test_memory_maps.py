"""Memory-mapped embeddings (#43): read as stored, in blocks, their pages released as they are read."""

import importlib
import sys

import numpy as np
import pytest
from sklearn.datasets import load_digits
from sklearn.decomposition import PCA

from datasetequity import DatasetEquity, LikelihoodBank
from datasetequity._io import release_pages
from datasetequity._validation import check_embeddings, finite_rows, zero_rows
from datasetequity.cli import main
from datasetequity.embedding import load_precomputed

pca_module = importlib.import_module("datasetequity.projection.pca")
linux = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the resident set from /proc/self/statm")


def _resident_mb() -> float:
    import resource

    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * resource.getpagesize() / 1e6


def _digits_file(tmp_path, dtype="float16"):
    """The digits as a float16 .npy (every value exact in float16), memory-mapped, and in memory as float32."""
    X = load_digits().data.astype(dtype)
    np.save(tmp_path / f"digits-{dtype}.npy", X)
    return np.load(tmp_path / f"digits-{dtype}.npy", mmap_mode="r"), X.astype(np.float32)


def _ones_map(path, rows: int) -> np.ndarray:
    """A (rows, 1280) float16 .npy of ones written at ``path``, memory-mapped read-only."""
    written = np.lib.format.open_memmap(path, mode="w+", dtype=np.float16, shape=(rows, 1280))
    written[:] = 1
    written.flush()
    del written
    return np.load(path, mmap_mode="r")


@linux
def test_a_pass_over_a_memory_map_releases_its_pages(tmp_path):
    mapped = _ones_map(tmp_path / "big.npy", 50_000)  # 128 MB
    before = _resident_mb()
    assert finite_rows(mapped).all() and not zero_rows(mapped).any()
    released = _resident_mb() - before
    for start in range(0, len(mapped), 8192):  # the same pass without releasing: the measure can see it
        float(mapped[start:start + 8192].sum(dtype=np.float32))
    held = _resident_mb() - before
    assert released < 20 and held > 100, (released, held)


@linux
def test_the_pca_shift_reads_its_spread_rows_without_mapping_the_file_whole(tmp_path):
    # Each row read from a map faults in a window of the file around it: 4,096 rows spread over
    # a 1,000,000-row file read at once had mapped all of it (2.5 GB) for the time of the read.
    import threading
    import time

    mapped = _ones_map(tmp_path / "big.npy", 160_000)  # 410 MB
    before, peak, done = _resident_mb(), [0.0], threading.Event()

    def watch():
        while not done.is_set():
            peak[0] = max(peak[0], _resident_mb())
            time.sleep(0.002)

    watcher = threading.Thread(target=watch)
    watcher.start()
    spread = pca_module._spread_rows(mapped, 4096)
    done.set()
    watcher.join()
    assert spread.shape == (4096, 1280) and (spread == 1).all()
    assert peak[0] - before < 100, f"{peak[0] - before:.0f} MB resident while reading 4,096 rows of a 410 MB map"
    np.testing.assert_array_equal(pca_module._spread_rows(np.arange(10.0)[:, None], 4), [[0.0], [3.0], [6.0], [9.0]])


def test_release_pages_leaves_other_arrays_and_copy_on_write_maps_alone(tmp_path):
    np.save(tmp_path / "x.npy", np.arange(12.0).reshape(3, 4))
    private = np.load(tmp_path / "x.npy", mmap_mode="c")
    private[0, 0] = 99.0  # a copy-on-write change lives only in this process's pages
    release_pages(private[:2])
    assert private[0, 0] == 99.0
    in_memory = np.ones((3, 4))
    release_pages(in_memory)
    assert (in_memory == 1).all()
    shared = np.load(tmp_path / "x.npy", mmap_mode="r")
    release_pages(shared[1:])  # dropped from the resident set, read again from the file
    assert shared.tolist() == np.arange(12.0).reshape(3, 4).tolist()


def test_a_float16_memory_map_is_checked_as_stored_and_fitted_as_its_values(tmp_path, monkeypatch):
    mapped, values = _digits_file(tmp_path)
    checked = check_embeddings(mapped)
    assert isinstance(checked, np.memmap) and checked.dtype == np.float16  # no float32 copy of the file
    ids = [f"digit-{i}" for i in range(len(values))]
    for gram in (False, True):  # the small path (scikit-learn's PCA) and the blocked covariance
        if gram:
            monkeypatch.setattr(pca_module, "GRAM_MIN_VALUES", 0)
            monkeypatch.setattr(pca_module, "_BLOCK", 500)
        from_map = DatasetEquity(seed=0).fit(mapped, sample_ids=ids)
        from_memory = DatasetEquity(seed=0).fit(values, sample_ids=ids)
        assert from_map.n_features_in_ == 64
        for name, likelihood in from_memory.likelihoods_.items():
            np.testing.assert_array_equal(from_map.likelihoods_[name], likelihood, err_msg=name)
        np.testing.assert_array_equal(from_map.space_, from_memory.space_)


def test_a_memory_map_with_a_bad_row_is_refused_by_its_sample_id(tmp_path):
    X = load_digits().data[:50].astype(np.float16)
    X[17, 3] = np.inf
    np.save(tmp_path / "bad.npy", X)
    with pytest.raises(ValueError, match="1 row.*'s17'"):
        DatasetEquity().fit(np.load(tmp_path / "bad.npy", mmap_mode="r"), sample_ids=[f"s{i}" for i in range(50)])


def test_blocked_pca_of_sorted_rows_far_from_the_origin_equals_scikit_learn(monkeypatch):
    # The shift (the mean of a spread sample of rows) must not depend on the rows' order: sorted by
    # class the first block is one digit only, and an offset of 1000 makes any cancellation show.
    digits = load_digits()
    X = (digits.data[np.argsort(digits.target, kind="stable")] + 1000).astype(np.float32)
    monkeypatch.setattr(pca_module, "GRAM_MIN_VALUES", 0)
    monkeypatch.setattr(pca_module, "_BLOCK", 300)
    fit, points = pca_module.fit_pca(X, 10)
    reference = PCA(10, svd_solver="full").fit(X.astype(np.float64))
    assert np.abs(fit.components - reference.components_).max() < 1e-4
    assert np.abs(fit.mean - reference.mean_).max() < 1e-6
    assert np.abs(points - reference.transform(X.astype(np.float64))).max() < 1e-3


def test_cluster_reads_a_float16_npy_as_a_memory_map_and_banks_it_as_its_float32_values(tmp_path):
    mapped, values = _digits_file(tmp_path)
    ids, embeddings = load_precomputed(tmp_path / "digits-float16.npy")
    assert isinstance(embeddings, np.memmap) and embeddings.dtype == np.float16
    np.save(tmp_path / "digits-float32.npy", values)
    for dtype in ("float16", "float32"):
        assert main(["cluster", str(tmp_path / f"digits-{dtype}.npy"), "--out", str(tmp_path / dtype), "--clusters", "skip", "--quiet"]) == 0
    half, single = (LikelihoodBank.load(tmp_path / dtype).to_pandas() for dtype in ("float16", "float32"))
    assert half["sample_id"].tolist() == single["sample_id"].tolist() == [str(i) for i in range(len(values))]
    np.testing.assert_array_equal(half["likelihood"], single["likelihood"])


def _store_of(tmp_path, dtype="float32"):
    """A store of 12 images' embeddings (digits rows, exact in float16) over shards of 5."""
    from datasetequity.store import EmbeddingStore

    vectors = load_digits().data[:12].astype(np.float32)
    store = EmbeddingStore(tmp_path / dtype, "m", 64, dtype=dtype, shard_size=5)
    store.add([f"s{i}" for i in range(12)], [f"fp{i}" for i in range(12)], vectors)
    store.flush()
    return store, vectors


@pytest.mark.parametrize("dtype", ["float32", "float16"])
def test_a_store_too_large_for_memory_is_combined_into_a_memory_map_with_the_same_values(tmp_path, monkeypatch, dtype):
    import datasetequity.store as store_module

    store, vectors = _store_of(tmp_path, dtype)
    single = [[f"fp{i}"] for i in (3, 0, 11, 7)]
    pairs = [[f"fp{i}", f"fp{i + 6}"] for i in range(6)]

    def every_kind():
        return {"mean": store.combined(single, "mean"), "pairs": store.combined(pairs, "mean"), "concat": store.combined(pairs, "concat")}

    in_memory = every_kind()
    monkeypatch.setattr(store_module, "IN_MEMORY_MAX_BYTES", 0)
    on_disk = every_kind()
    for name, matrix in on_disk.items():
        assert isinstance(matrix, np.memmap), name
        np.testing.assert_array_equal(np.asarray(matrix, np.float32), in_memory[name], err_msg=name)
    assert on_disk["mean"].dtype == np.dtype(dtype)  # one view: stored values as they are; a mean: float32
    assert on_disk["pairs"].dtype == np.float32
    np.testing.assert_array_equal(in_memory["mean"], vectors[[3, 0, 11, 7]])
    # one matrix kept (the last sample list's), found again by its digest rather than rebuilt
    kept = list((store.folder / "matrices").glob("*.npy"))
    assert len(kept) == 1
    before = kept[0].stat().st_mtime_ns
    np.testing.assert_array_equal(store.combined(pairs, "concat"), in_memory["concat"])
    assert kept[0].stat().st_mtime_ns == before
    kept[0].write_bytes(b"damaged")  # a damaged cache is made again, never read as values
    np.testing.assert_array_equal(store.combined(pairs, "concat"), in_memory["concat"])


def test_cluster_of_an_embed_folder_too_large_for_memory_gives_the_same_bank(sample_folder, tmp_path, monkeypatch):
    import datasetequity.store as store_module

    assert main(["embed", str(sample_folder), "--out", str(tmp_path / "emb"), "--quiet"]) == 0
    assert main(["cluster", str(tmp_path / "emb"), "--out", str(tmp_path / "memory"), "--clusters", "skip", "--quiet"]) == 0
    monkeypatch.setattr(store_module, "IN_MEMORY_MAX_BYTES", 0)
    assert main(["cluster", str(tmp_path / "emb"), "--out", str(tmp_path / "mapped"), "--clusters", "skip", "--quiet"]) == 0
    assert len(list((tmp_path / "emb" / "store").glob("*/matrices/*.npy"))) == 1
    memory, mapped = (LikelihoodBank.load(tmp_path / name).to_pandas() for name in ("memory", "mapped"))
    assert memory["sample_id"].tolist() == mapped["sample_id"].tolist() and len(memory) == 45
    for column in [c for c in memory.columns if c.startswith("likelihood")]:
        np.testing.assert_array_equal(memory[column], mapped[column], err_msg=column)
