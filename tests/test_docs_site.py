"""The documentation site: it builds with warnings as errors, the README is short and the site's
home page is the README, the reference holds every flag and public name, and the README's
training snippet runs as written (issue #41)."""

import importlib.util
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def site_home(readme: str) -> str:
    """docs/index.md: the README with its links made relative to docs/."""
    return readme.replace("](docs/", "](")


def test_the_readme_is_short_and_the_site_home_is_it():
    text = README.read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 200
    home = (ROOT / "docs" / "index.md").read_text(encoding="utf-8")
    assert home == site_home(text), ("docs/index.md is the README with its links made relative to docs/: rewrite it with "
                                     "python -c \"import pathlib as p; p.Path('docs/index.md').write_text(p.Path('README.md')"
                                     ".read_text().replace('](docs/', ']('))\"")


def test_every_file_the_readme_links_exists():
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", README.read_text(encoding="utf-8")):
        if not target.startswith("http"):
            assert (ROOT / target).is_file(), target


@pytest.mark.skipif(importlib.util.find_spec("mkdocs") is None or importlib.util.find_spec("mkdocstrings") is None,
                    reason="the dev (or docs) extra installs mkdocs and mkdocstrings")
def test_the_site_builds_with_warnings_as_errors(tmp_path):
    """mkdocs build --strict: a broken link or anchor, a page out of the nav's reach or a docstring
    the API reference cannot read fails it."""
    result = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                            cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    api = (tmp_path / "site" / "reference" / "api" / "index.html").read_text(encoding="utf-8")
    assert "pca_components" in api  # DatasetEquity's parameters, filled from the option table at import


def test_every_flag_and_public_name_is_in_the_reference():
    from datasetequity import __all__ as public
    from datasetequity.cli.parser import build_parser

    options = (ROOT / "docs" / "options.md").read_text(encoding="utf-8")
    parser = build_parser()
    missing = sorted({(name, flag) for name, command in parser.commands.items() for action in command._actions
                      for flag in action.option_strings
                      if flag.startswith("--") and flag not in ("--help", "--weights") and f"`{flag}`" not in options})
    assert missing == [], "flags docs/options.md does not list"
    keys = {option.name for command in parser.commands.values() for option in command.declared.values()}
    assert sorted(k for k in keys if f"`{k}`" not in options and k != "weights") == []
    api = (ROOT / "docs" / "reference" / "api.md").read_text(encoding="utf-8")
    assert sorted(name for name in public if name != "__version__" and not re.search(rf"\b{name}\b", api)) == []


def test_the_readmes_training_snippet_runs_as_written(analyzed, tmp_path, monkeypatch):
    torch = pytest.importorskip("torch")
    from torch import nn

    from datasetequity import LikelihoodBank

    monkeypatch.chdir(tmp_path)
    shutil.copytree(analyzed.out, tmp_path / "runs" / "sample")
    block = README.read_text(encoding="utf-8").split("## Training with the weights", 1)[1]
    block = block.split("```python\n", 1)[1].split("\n```", 1)[0]
    ids = LikelihoodBank.load(analyzed.out).sample_ids
    my_dataset = [{"sample_id": i, "image": torch.rand(3, 8, 8), "label": n % 3} for n, i in enumerate(ids)]
    given = {"my_dataset": my_dataset, "model": nn.Sequential(nn.Flatten(), nn.Linear(3 * 8 * 8, 3))}
    exec(compile(block, "README.md Training with the weights", "exec"), given)
    weights = given["batch"]["sample_weight"]
    assert given["loss"].ndim == 0 and torch.isfinite(given["loss"])
    assert float(weights.min()) >= 0.1 / 1.1 - 1e-6 and float(weights.max()) <= 1.0


def test_the_readmes_first_command_runs_the_main_job(tmp_path, monkeypatch, capsys):
    """The README's first set-up command after its install: the sample written, then analyzed."""
    from datasetequity.cli import main

    first = README.read_text(encoding="utf-8").split("```bash\n", 1)[1].split("\n```", 1)[0]
    steps = [step.strip() for step in first.split("&&") if step.strip().startswith("datasetequity ")]
    assert [s.split()[1] for s in steps] == ["sample", "analyze"]
    monkeypatch.chdir(tmp_path)
    for step in steps:
        assert main(step.split()[1:]) == 0, step
    assert (tmp_path / "runs" / "sample" / "bank.parquet").is_file() and (tmp_path / "runs" / "sample" / "report.html").is_file()
    assert "night/temple_night" in capsys.readouterr().out  # the summary names the rarest samples


# Every fenced shell or Python block of the README and docs/, and what runs it. A block added to the
# docs fails test_every_docs_block_is_run_or_says_why until it is run by a test or listed here with
# the reason it cannot be.
RUN_BY = {
    "README.md": ["test_the_readmes_first_command_runs_the_main_job (all but its install)", ".ci/run: the test command, in CI",
                  "test_the_readmes_training_snippet_runs_as_written"],
    "docs/index.md": ["the README's (test_the_readme_is_short_and_the_site_home_is_it)"] * 3,
    "docs/quickstart.md": ["tests/test_docs_commands.py::test_the_quickstart_runs_as_written"] * 5,
    "docs/guide/python.md": ["tests/test_docs_commands.py::test_the_readmes_python_block_runs_as_written"],
    "docs/guide/training.md": ["test_the_training_guides_snippet_runs_as_written"],
    "docs/backends.md": [".ci/run runs .ci/vision-env after the suite"],
    **{f"docs/recipes/{name}.md": ["tests/test_torch/test_recipes.py"] for name in
       ("detectron2_dd3d", "fiftyone", "lightning", "mmdet3d_head", "object_boxes", "plain_loop")},
}
NOT_RUN = {
    "docs/ray.md": ["needs a Ray cluster (ray up / kubectl): tests/test_ray.py runs the same embed on a local Ray instance"] * 2,
}


def _fenced_blocks(path: Path) -> int:
    return len(re.findall(r"^```(?:bash|python|sh|console)\n", path.read_text(encoding="utf-8"), flags=re.M))


def test_every_docs_block_is_run_or_says_why():
    files = [README, *sorted((ROOT / "docs").rglob("*.md"))]
    counted = {str(p.relative_to(ROOT)): _fenced_blocks(p) for p in files if _fenced_blocks(p)}
    listed = {name: len(RUN_BY.get(name, [])) + len(NOT_RUN.get(name, [])) for name in set(RUN_BY) | set(NOT_RUN)}
    assert counted == listed
    run, total = sum(len(v) for v in RUN_BY.values()), sum(counted.values())
    assert (run, total) == (20, 22)  # the count the docs state (docs/contributing.md)


def test_the_training_guides_snippet_runs_as_written(analyzed):
    import torch
    from torch import nn
    from torch.utils.data import DataLoader

    from datasetequity import LikelihoodBank

    block = (ROOT / "docs" / "guide" / "training.md").read_text(encoding="utf-8").split("```python\n", 1)[1].split("\n```", 1)[0]
    bank = LikelihoodBank.load(analyzed.out)
    my_dataset = [{"sample_id": i, "image": torch.rand(3, 8, 8), "label": n % 3} for n, i in enumerate(bank.sample_ids)]
    given = {"my_dataset": my_dataset, "bank": bank, "DataLoader": DataLoader, "nn": nn,
             "model": nn.Sequential(nn.Flatten(), nn.Linear(3 * 8 * 8, 3))}
    exec(compile(block, "docs/guide/training.md", "exec"), given)
    assert torch.isfinite(given["loss"])
