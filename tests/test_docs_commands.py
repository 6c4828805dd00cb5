"""The docs' commands run as written: each command of the Datasets table (docs/guide/datasets.md), on a fake of that
dataset's layout laid out where the command looks (``/data/...`` under a temporary folder, the
command's relative paths in the working folder). A flag renamed or a required one left out (the
table's commands once all lacked ``--out``) fails here."""

from __future__ import annotations

import json
import re
import shlex
import shutil
from pathlib import Path

import pytest
from fakes import make_bdd100k, make_coco, make_hf, make_kitti, make_nuscenes, make_waymo, make_webdataset

from datasetequity import LikelihoodBank
from datasetequity.cli import main

DOCS = Path(__file__).resolve().parents[1] / "docs"
# Added to every command: no report and a PCA picture keep each run to seconds; nothing else changes.
QUICK = ["--quiet", "--no-report", "--projection", "pca"]


def datasets_table_commands() -> dict[str, str]:
    """The Datasets table's command of each dataset, its optional ``[...]`` parts left out."""
    section = (DOCS / "guide" / "datasets.md").read_text(encoding="utf-8")
    commands = {}
    for line in section.splitlines():
        cells = [cell.strip() for cell in line.strip().strip("|").split(" | ")]
        if len(cells) < 2 or not cells[1].startswith("`analyze "):
            continue
        command = re.match(r"`([^`]*)`", cells[1]).group(1)
        commands[cells[0]] = re.sub(r"\s*\[[^\]]*\]", "", command).replace("\\|", "|")
    return commands


def test_the_table_lists_every_dataset_with_a_command():
    assert set(datasets_table_commands()) == {"KITTI 3D", "nuScenes", "Waymo v2", "BDD100K", "COCO",
                                              "Hugging Face `datasets` (saved locally)", "WebDataset", "object storage"}


@pytest.fixture(scope="module")
def layouts(tmp_path_factory, photos):
    """Every fake where the table's commands look for it: ``<root>/data/...`` for the absolute
    paths, the relative ones (``annotations/``, ``./my_dataset``, ``shards/``) in ``root``."""
    root = tmp_path_factory.mktemp("docs")
    data = root / "data"
    make_kitti(data, photos)
    make_nuscenes(data, photos, version="v1.0-trainval")
    make_waymo(data, photos)
    make_bdd100k(data, photos)
    images, annotations, _ = make_coco(root / "coco_fake", photos)
    (data / "coco").mkdir()
    shutil.move(str(images), data / "coco" / "train2017")
    (root / "annotations").mkdir()
    shutil.move(str(annotations), root / "annotations" / "instances_train2017.json")
    make_hf(root / "hf_fake", photos)
    shutil.copytree(root / "hf_fake" / "disk", root / "my_dataset")
    make_webdataset(root / "shards", photos)
    return root


@pytest.mark.parametrize("dataset", ["KITTI 3D", "nuScenes", "Waymo v2", "BDD100K", "COCO", "Hugging Face `datasets` (saved locally)",
                                     "WebDataset"])
def test_each_datasets_table_command_runs_as_written(dataset, layouts, monkeypatch):
    command = datasets_table_commands()[dataset]
    if dataset == "nuScenes":
        pytest.importorskip("nuscenes", reason="--split train reads the scene lists of nuscenes-devkit (pip install --no-deps "
                                               "nuscenes-devkit; the test command installs it)")
    if dataset == "WebDataset":  # the fake has 3 shards where the example names 100
        assert "{000000..000099}" in command
        command = command.replace("{000000..000099}", "{000000..000002}")
    monkeypatch.chdir(layouts)
    args = [word.replace("/data/", f"{layouts}/data/", 1) if word.startswith("/data/") else word for word in shlex.split(command)]
    assert main([*args, *QUICK]) == 0, command
    out = layouts / args[args.index("--out") + 1]
    assert len(LikelihoodBank.load(out)) > 0


def _python_block() -> str:
    section = (DOCS / "guide" / "python.md").read_text(encoding="utf-8")
    return section.split("```python\n", 1)[1].split("\n```", 1)[0]


def test_the_readmes_python_block_runs_as_written(sample_folder, analyzed, tmp_path, monkeypatch, capsys):
    """Every line of docs/guide/python.md's block, run in a folder where `datasetequity sample data/sample`
    and the first analyze have run (the shared run: its embeddings are reused). The names the
    block takes from the reader (embeddings of their own) are real embeddings of the sample."""
    import shutil

    import numpy as np

    monkeypatch.chdir(tmp_path)
    shutil.copytree(sample_folder, tmp_path / "data" / "sample")
    shutil.copytree(analyzed.out, tmp_path / "runs" / "sample")
    embeddings = np.load(analyzed.out / "fitted.npz")["space"].astype(np.float32)  # the sample's PCA space: embeddings of its own
    given = {"embeddings": embeddings, "ids": [f"s{i}" for i in range(len(embeddings))],
             "new_embeddings": embeddings[:5] + 0.01, "likelihoods": np.array([0.1, 0.5, 1.0])}
    import pandas as pd

    bank_ids = pd.read_parquet(analyzed.out / "bank.parquet")["sample_id"]  # a model's results on the sample: night ones wrong
    given["results"] = pd.DataFrame({"sample_id": bank_ids, "correct": (~bank_ids.str.startswith("night/")).astype(int)})
    block = _python_block()
    assert "score(" in block and "de.InvalidOptionError" in block
    exec(compile(block, "docs/guide/python.md", "exec"), given)
    assert "min_samples must be an integer >= 1, got 0" in capsys.readouterr().out
    assert len(given["scored"]) == 3 and "weight" in given["scored"]  # the three night crops
    rarity = given["rarity"].set_index("slice")
    assert rarity.loc["all", "n"] == 45 and rarity.loc["L < 0.5", "value"] < rarity.loc["L >= 0.5", "value"]
    assert len(given["model_picks"]) == 2 and given["model_picks"]["sample_id"].isin([str(i) for i in range(5)]).all()
    assert given["picks"]["path"].str.startswith("temple_night_").all() and len(given["picks"]) == 2
    assert "weight" in __import__("pandas").read_csv(tmp_path / "runs" / "bank.csv").columns
    assert (tmp_path / "runs" / "sample" / "report.html").stat().st_size > 10_000
    assert len(__import__("pandas").read_csv(tmp_path / "runs" / "bank.tsv", sep="\t")) == 45


def _blocks(text: str, language: str) -> list[str]:
    return [block.split("\n```", 1)[0] for block in text.split(f"```{language}\n")[1:]]


def test_the_quickstart_runs_as_written(layouts, monkeypatch, capsys):
    """docs/quickstart.md, top to bottom: each shell command through the command line (with the
    quick flags, as above), each Python block executed, the dataset under /data/ being the fake's."""
    text = (DOCS / "quickstart.md").read_text(encoding="utf-8")
    monkeypatch.chdir(layouts)
    ran = 0
    for position, kind, block in sorted([(text.index(b), "bash", b) for b in _blocks(text, "bash")] +
                                        [(text.index(b), "python", b) for b in _blocks(text, "python")]):
        if kind == "bash":
            words = shlex.split(block)
            assert words[0] == "datasetequity", block
            args = [w.replace("/data/", f"{layouts}/data/", 1) if w.startswith("/data/") else w for w in words[1:]]
            extra = QUICK if args[0] == "analyze" else []
            assert main([*args, *extra]) == 0, block
        else:
            exec(compile(block.replace('"/data/', f'"{layouts}/data/'), "docs/quickstart.md", "exec"), {})
        ran += 1
    assert ran == 5
    assert "sample_weight" not in capsys.readouterr().err
    exported = json.loads((layouts / "runs" / "coco" / "instances_train2017_equity.json").read_text())
    assert all("datasetequity" in image for image in exported["images"])
