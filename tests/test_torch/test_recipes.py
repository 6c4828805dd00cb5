"""Every recipe in docs/recipes runs as written, from a folder laid out like the README's demo."""

import re
import shutil
from pathlib import Path

import pytest

RECIPES = Path(__file__).resolve().parents[2] / "docs" / "recipes"


def _code(recipe: Path) -> str:
    blocks = re.findall(r"```python\n(.*?)```", recipe.read_text(), flags=re.S)
    assert blocks, f"{recipe.name} has no python block"
    return "\n".join(blocks)


@pytest.fixture
def demo_cwd(tmp_path, sample_folder, analyzed, monkeypatch):
    shutil.copytree(sample_folder, tmp_path / "data" / "sample")
    shutil.copytree(analyzed.out, tmp_path / "runs" / "sample", ignore=shutil.ignore_patterns("store"))
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _kitti_objects(folder: Path, photos) -> None:
    """data/KITTI3D (a KITTI layout of real photos) and its object bank runs/kitti_objects."""
    from fakes import make_kitti

    from datasetequity.pipeline import analyze

    kitti = make_kitti(folder / "data", photos)
    analyze(kitti, folder / "runs" / "kitti_objects", dataset_options={"dataset": "kitti", "unit": "object"}, projection="pca",
            progress=False)


@pytest.mark.parametrize("name", ["plain_loop", "lightning", "detectron2_dd3d", "mmdet3d_head", "object_boxes"])
def test_recipe_runs(name, demo_cwd, capsys, photos):
    if name == "lightning":
        pytest.importorskip("lightning", reason="the Lightning recipe needs the 'lightning' extra")
    if name == "object_boxes":
        _kitti_objects(demo_cwd, photos)
    namespace = {"__name__": f"recipe_{name}"}
    exec(compile(_code(RECIPES / f"{name}.md"), f"{name}.md", "exec"), namespace)
    printed = capsys.readouterr().out
    assert printed.strip(), "each recipe ends by printing what it trained"
    if name == "lightning":
        assert namespace["monitor"].seen == 90  # 45 photos x 2 epochs, every one weighted
    if name == "plain_loop":
        assert "last loss" in printed
    if name == "object_boxes":  # every box of the last batch weighed from the bank, none by the default
        bank, ids = namespace["bank"], namespace["batch"]["object_ids"]
        assert all(i in bank for i in ids) and len(ids) == len(namespace["weights"])
