import shutil

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from datasetequity import LikelihoodBank, analyze
from datasetequity.cli import main
from datasetequity.quality import knn_agreement
from datasetequity.score import bank_embeddings, score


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
    assert (table["nn_distance"] < 1e-4).all() and not table["novel"].any()  # the same image, up to float round-off
    np.testing.assert_array_equal(table["cluster_id"], bank.loc[table.index, "cluster_id"])
    np.testing.assert_allclose(table["likelihood"], bank.loc[table.index, "likelihood"])
    # Placed at the median of its nearest training samples' coordinates: next to itself.
    shift = np.linalg.norm(table[["x", "y", "z"]].to_numpy() - bank.loc[table.index, ["x", "y", "z"]].to_numpy(), axis=1)
    spread = bank[["x", "y", "z"]].to_numpy().std()
    assert np.median(shift) < 0.5 * spread
    assert pd.read_parquet(tmp_path / "scores.parquet")["weight"].between(0.1 / 1.1 - 1e-9, 1.0).all()  # [eta / (eta + 1), 1]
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


def test_knn_agreement(scored_run, capsys):
    bank = LikelihoodBank.load(scored_run)
    groups = bank.to_pandas()["sample_id"].str.split("/").str[0]
    result = knn_agreement(bank_embeddings(bank, scored_run), groups, k=5)
    assert result["agreement"] > 0.9 and result["lift"] > 1.5
    shuffled = knn_agreement(bank_embeddings(bank, scored_run), groups.sample(frac=1, random_state=0).to_numpy(), k=5)
    assert shuffled["lift"] < result["lift"]


def test_score_takes_the_run_folder_or_its_bank_parquet(scored_run, sample_folder, tmp_path):
    for k, bank in enumerate((scored_run, scored_run / "bank.parquet")):
        out = tmp_path / f"s{k}.parquet"
        assert main(["score", str(bank), str(sample_folder / "night"), "--out", str(out), "--quiet"]) == 0
        assert len(pd.read_parquet(out)) == 3  # was "[Errno 20] Not a directory" for bank.parquet


def _lift(text: str) -> float:
    import re

    return float(re.search(r"lift ([0-9.]+)x", text).group(1))


def test_quality_command_measures_agreement_with_a_metadata_column(sample_folder, tmp_path, capsys):
    # A manifest whose 'group' column is the photo the crop came from, and a shuffled copy of it.
    rows = sorted(p for p in sample_folder.rglob("*.jpg"))
    groups = [p.parent.name for p in rows]
    shuffled = list(np.random.default_rng(0).permutation(groups))
    manifest = pd.DataFrame({"id": [p.stem + p.parent.name for p in rows], "path": [str(p) for p in rows],
                             "group": groups, "shuffled": shuffled})
    manifest.to_csv(tmp_path / "photos.csv", index=False)
    assert main(["analyze", str(tmp_path / "photos.csv"), "--out", str(tmp_path / "run"), "--quiet", "--no-report",
                 "--allow-outside-root"]) == 0
    capsys.readouterr()
    assert main(["quality", str(tmp_path / "run" / "bank.parquet"), "--by", "group", "--k", "5"]) == 0
    grouped = _lift(capsys.readouterr().out)
    assert main(["quality", str(tmp_path / "run"), "--by", "shuffled", "--k", "5"]) == 0
    assert grouped > 1.5 > _lift(capsys.readouterr().out)


def _perturbed_checkpoint(path):
    import torch

    from datasetequity.embedding.efficientnet_lite import efficientnet_lite0_weights

    state = torch.load(efficientnet_lite0_weights(), map_location="cpu", weights_only=True)
    name = next(k for k in state if k.endswith("weight") and state[k].ndim == 4 and state[k].shape[0] >= 320)
    state[name] = state[name] * 1.5
    torch.save(state, path)
    return path


@pytest.mark.parametrize("option", ["checkpoint", "runtime"])
def test_banks_made_with_a_checkpoint_or_onnx_are_scored_with_that_model(sample_folder, tmp_path, option):
    images = tmp_path / "images"
    shutil.copytree(sample_folder / "night", images / "night")
    shutil.copytree(sample_folder / "flower", images / "flower")
    if option == "checkpoint":
        setting = {"checkpoint": _perturbed_checkpoint(tmp_path / "tuned.pth")}
    else:
        import onnxruntime  # noqa: F401  (a core dependency: its absence is a failure, not a skip)
        setting = {"runtime": "onnx"}
    result = analyze(images, tmp_path / "run", progress=False, projection="pca", **setting)
    assert result.bank.meta["model"]["embed"][option] is not None
    # Scoring the training images again must rebuild that same model: each finds itself.
    table = score(tmp_path / "run", images, progress=False).set_index("sample_id")
    assert (table["nearest_id"] == table.index).all() and (table["nn_distance"] < 1e-3).all()
    if option == "checkpoint":
        # A changed checkpoint file is no longer the bank's model: refused, not mixed.
        _perturbed_checkpoint(tmp_path / "tuned.pth")
        import torch
        state = torch.load(tmp_path / "tuned.pth", weights_only=True)
        first = next(iter(state))
        state[first] = state[first] + 1
        torch.save(state, tmp_path / "tuned.pth")
        with pytest.raises(ValueError, match="model id"):
            score(tmp_path / "run", images, progress=False)


def test_a_bank_made_with_the_removed_fft_backend_still_loads_and_scores(sample_folder, tmp_path, monkeypatch):
    # Earlier releases had a PyTorch FFT t-SNE backend; their banks record tsne_backend "fft".
    # Make one (the backend's name let through; the t-SNE then runs as scikit-learn's).
    import dataclasses
    import importlib
    import json

    from datasetequity import fit_options

    let_through = tuple(dataclasses.replace(o, check=None, choices=None) if o.name == "tsne_backend" else o
                        for o in fit_options.FIT_OPTIONS)
    with monkeypatch.context() as earlier_release:
        earlier_release.setattr(fit_options, "FIT_OPTIONS", let_through)
        for name in ("datasetequity.projection", "datasetequity.projection.tsne"):
            module = importlib.import_module(name)
            earlier_release.setattr(module, "check_backend", lambda backend: backend)
        analyze(sample_folder, tmp_path / "run", progress=False, tsne_backend="fft")
    assert json.loads((tmp_path / "run" / "bank.json").read_text())["parameters"]["tsne_backend"] == "fft"
    table = score(tmp_path / "run", sample_folder, tmp_path / "scores.parquet", progress=False)
    bank = LikelihoodBank.load(tmp_path / "run").to_pandas().set_index("sample_id")
    assert len(table) == 45 and not table["novel"].any()
    np.testing.assert_allclose(table.set_index("sample_id")["likelihood"], bank.loc[table["sample_id"], "likelihood"])
    with pytest.raises(ValueError, match="fft t-SNE backend was removed"):
        analyze(sample_folder, tmp_path / "new", progress=False, tsne_backend="fft")
    assert not (tmp_path / "new").exists()


def test_a_bank_of_the_eager_release_scores_on_eager_pytorch_and_a_rerun_never_mixes(sample_folder, tmp_path, monkeypatch, caplog):
    """Banks written before ONNX Runtime became the CPU default recorded no runtime and ran eager
    PyTorch: they score with it; rerunning analyze on such a folder resumes with eager PyTorch, and
    asking for ONNX embeds everything again: one bank never mixes the two runtimes' embeddings."""
    import json
    import logging

    from datasetequity.embed_config import EmbedConfig
    from datasetequity.embedding import EfficientNetLite0

    images = tmp_path / "images"
    shutil.copytree(sample_folder / "night", images / "night")
    shutil.copytree(sample_folder / "flower", images / "flower")
    original = EmbedConfig.record

    def as_the_earlier_release(self, backend):
        record = original(self, backend)
        record["embed"]["runtime"] = None  # what the release before wrote for eager PyTorch
        return record

    with monkeypatch.context() as earlier_release:
        earlier_release.setattr(EmbedConfig, "record", as_the_earlier_release)
        analyze(images, tmp_path / "run", progress=False, projection="pca", runtime="torch")
    old = json.loads((tmp_path / "run" / "bank.json").read_text())["model"]
    assert old["embed"]["runtime"] is None and "runtime" not in old and old["id"] == EfficientNetLite0(runtime="torch").model_id
    assert EfficientNetLite0().runtime == "onnx"  # the default now
    table = score(tmp_path / "run", images, progress=False).set_index("sample_id")
    assert (table["nearest_id"] == table.index).all() and (table["nn_distance"] < 1e-3).all()  # rebuilt as eager PyTorch

    with caplog.at_level(logging.WARNING, logger="datasetequity"):
        resumed = analyze(images, tmp_path / "run", progress=False, projection="pca")
    # Rerun under the new default: the folder's eager embeddings are reused, with their runtime.
    assert resumed.embedded == 0 and resumed.bank.meta["model"]["id"] == old["id"]
    assert resumed.bank.meta["model"]["embed"]["runtime"] == "torch"
    assert "made with runtime torch, precision fp32: resuming with runtime torch (pass --runtime onnx" in caplog.text
    # Asked for ONNX Runtime: every image again; none of the eager embeddings enter its bank.
    rerun = analyze(images, tmp_path / "run", progress=False, projection="pca", runtime="onnx")
    assert rerun.embedded == 15
    new = rerun.bank.meta["model"]
    assert new["embed"]["runtime"] == "onnx" and new["id"] == EfficientNetLite0().model_id != old["id"]
    assert bank_embeddings(rerun.bank, tmp_path / "run").shape == (15, 1280)
    store = json.loads((tmp_path / "run" / "store" / new["id"] / "store.json").read_text())
    assert store["config"]["runtime"] == "onnx"  # the bank's store holds ONNX Runtime's embeddings only
    again = score(tmp_path / "run", images, progress=False).set_index("sample_id")
    assert (again["nearest_id"] == again.index).all() and (again["nn_distance"] < 1e-3).all()
    # Now the folder holds both: the default's own embeddings are used, nothing is resumed from the other.
    assert analyze(images, tmp_path / "run", progress=False, projection="pca").bank.meta["model"]["id"] == new["id"]


def test_a_half_precision_bank_scores_and_resumes_in_half_precision(sample_folder, tmp_path, caplog):
    """A bank made in half precision (a GPU's default; the CPU's float16 autocast here) records it:
    score rebuilds it, and a rerun under the CPU's default resumes with it instead of mixing in
    ONNX Runtime's float32 embeddings or embedding everything again."""
    import logging

    images = tmp_path / "images"
    shutil.copytree(sample_folder / "night", images / "night")
    made = analyze(images, tmp_path / "run", progress=False, projection="pca", precision="fp16")
    model = made.bank.meta["model"]
    assert (model["embed"]["runtime"], model["embed"]["precision"], model["precision"]) == ("torch", "fp16", "fp16")
    table = score(tmp_path / "run", images, progress=False).set_index("sample_id")
    assert (table["nearest_id"] == table.index).all() and (table["nn_distance"] < 1e-3).all()
    with caplog.at_level(logging.WARNING, logger="datasetequity"):
        resumed = analyze(images, tmp_path / "run", progress=False, projection="pca")
    assert resumed.embedded == 0 and resumed.bank.meta["model"]["id"] == model["id"]
    assert "made with runtime torch, precision fp16: resuming with runtime torch, precision fp16" in caplog.text
    # Asked for float32 on eager PyTorch: that setting is kept, so every image again, none mixed in.
    assert analyze(images, tmp_path / "run", progress=False, projection="pca", precision="fp32",
                   runtime="torch").embedded == len(table)
