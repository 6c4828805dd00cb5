import numpy as np
import pytest

from datasetequity.store import EmbeddingStore, FingerprintCache, file_fingerprint


def test_add_get_across_shards(tmp_path):
    store = EmbeddingStore(tmp_path, "m-1", 4, shard_size=3)
    vectors = np.arange(28, dtype=np.float32).reshape(7, 4)
    store.add([f"id{i}" for i in range(7)], [f"fp{i}" for i in range(7)], vectors)
    assert len(store.shards()) == 2  # 6 written, 1 queued
    store.flush()
    assert len(store.shards()) == 3
    reopened = EmbeddingStore(tmp_path, "m-1", 4)
    assert len(reopened) == 7 and "fp6" in reopened and "fp7" not in reopened
    np.testing.assert_array_equal(reopened.get(["fp6", "fp0", "fp3"]), vectors[[6, 0, 3]])
    with pytest.raises(KeyError, match="no stored embedding for fingerprint 'nope'"):
        reopened.get(["nope"])


def test_float16_storage(tmp_path):
    store = EmbeddingStore(tmp_path, "m", 3, dtype="float16")
    store.add(["a"], ["fa"], np.array([[0.1, 0.2, 1000.5]], np.float32))
    store.flush()
    got = EmbeddingStore(tmp_path, "m", 3).get(["fa"])
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, [[0.1, 0.2, 1000.5]], rtol=1e-3)


def test_model_mismatch_and_damage(tmp_path):
    EmbeddingStore(tmp_path, "m", 3)
    (tmp_path / "m" / "store.json").write_text('{"format_version": 1, "model_id": "other", "dim": 3}')
    with pytest.raises(ValueError, match="belongs to model 'other'"):
        EmbeddingStore(tmp_path, "m", 3)
    (tmp_path / "m" / "store.json").write_text("{broken")
    with pytest.raises(ValueError, match="is damaged"):
        EmbeddingStore(tmp_path, "m", 3)
    good = EmbeddingStore(tmp_path, "n", 3)
    (tmp_path / "n" / "shard-000000-deadbeef.parquet").write_bytes(b"not parquet")
    with pytest.raises(ValueError, match="shard-000000-deadbeef.parquet is damaged"):
        len(good)


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="store dtype must be one of"):
        EmbeddingStore(tmp_path, "m", 3, dtype="int8")
    store = EmbeddingStore(tmp_path, "m", 3)
    with pytest.raises(ValueError, match=r"Expected embeddings of shape \(n, 3\)"):
        store.add(["a"], ["f"], np.zeros((1, 4)))


def test_fingerprint_cache_skips_unchanged_files(tmp_path, monkeypatch):
    image = tmp_path / "a.jpg"
    image.write_bytes(b"abc" * 100)
    cache = FingerprintCache(tmp_path / "fp.parquet")
    first = cache.fingerprint(image)
    assert first == file_fingerprint(image)
    cache.save()
    import datasetequity.store as store_module

    calls = []
    monkeypatch.setattr(store_module, "file_fingerprint", lambda p: calls.append(p) or "new")
    reloaded = FingerprintCache(tmp_path / "fp.parquet")
    assert reloaded.fingerprint(image) == first and calls == []
    image.write_bytes(b"changed content")
    assert reloaded.fingerprint(image) == "new" and len(calls) == 1
