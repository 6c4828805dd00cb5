"""The HTML report: its data, its size bound, and how it renders in a real browser."""

import json
import os
import re
import shutil
import subprocess
from html import unescape
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from datasetequity import LikelihoodBank
from datasetequity.cli import main
from datasetequity.report import ReportLimits, report_data, write_figures

ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", "--no-first-run", "--hide-scrollbars", "--force-device-scale-factor=1", "--virtual-time-budget=5000"]


@pytest.fixture(scope="module")
def report_run(analyzed, tmp_path_factory):
    """The demo run with its report, written by the CLI as a user gets it."""
    out = tmp_path_factory.mktemp("report")
    shutil.copytree(analyzed.out, out / "run")
    errors = out / "run" / "errors.csv"
    errors.write_text(errors.read_text() + "broken,broken.jpg,decode,broken.jpg: not a recognised image format\n")
    assert main(["report", str(out / "run")]) == 0
    return out / "run"


def test_report_data_holds_every_section(analyzed):
    data = report_data(analyzed.bank, folder=analyzed.out)
    assert data["summary"]["samples"] == 45 and data["summary"]["eps"] == analyzed.bank.meta["parameters"]["eps"]
    assert data["scatter"]["three_d"] and data["scatter"]["shown"] == 45 and len(data["scatter"]["points"]) == 45
    assert sum(data["likelihood_histogram"]["counts"]) == 45
    assert sum(data["cluster_sizes"]["sizes"]) == 45 - analyzed.bank.counts()["noise"]
    assert data["galleries"]["rarest"][0]["size"] <= data["galleries"]["largest"][0]["size"]
    assert all(im["src"].startswith("data:image/jpeg;base64,") for g in data["galleries"]["rarest"] for im in g["images"])
    assert data["weights"]["curves"][0]["eta"] == 0.1 and data["weights"]["curves"][0]["w"][-1] == pytest.approx(0.1 / 1.1, abs=1e-5)
    # the rare tail's share of the weight, beside its head count: what the ranking gives in training signal
    likelihood = analyzed.bank.to_pandas()["likelihood"].to_numpy()
    weight = (0.1 + (1 - likelihood) ** 8) / 1.1  # the shipped eta 0.1, gamma 8
    tail = data["weights"]["tail"]
    assert tail["samples"] == int((likelihood < 0.5).sum()) and tail["below"] == 0.5
    assert tail["weight_share"] == pytest.approx(weight[likelihood < 0.5].sum() / weight.sum())


def test_the_report_speaks_of_the_chosen_likelihood(analyzed):
    from datasetequity.likelihood_estimators import ESTIMATOR_MEANINGS
    from datasetequity.report import render_report

    bank = analyzed.bank
    chosen = bank.meta["parameters"]["likelihood"]
    assert bank.meta["likelihood_meaning"] == {"estimator": chosen, "meaning": ESTIMATOR_MEANINGS[chosen]}
    data = report_data(bank, folder=analyzed.out)
    table = bank.to_pandas()
    rarest = data["galleries"]["rarest_samples"]
    # The first gallery: the samples with the lowest value of the bank's own likelihood column.
    assert [im["id"] for im in rarest[:3]] == table.nsmallest(3, "likelihood", keep="first")["sample_id"].tolist()
    assert all(im["src"].startswith("data:image/jpeg;base64,") for im in rarest)
    html = render_report(bank, folder=analyzed.out)
    header = html[html.index("<header>"):html.index("</header>")]
    assert f"<b>{chosen}</b>" in header and "|C<sub>i</sub>|" not in header
    assert html.index("Rarest samples (by") < html.index("Rarest clusters (cluster")  # the script draws it first


def test_downsampling_keeps_the_rarest_and_says_so(analyzed):
    data = report_data(analyzed.bank, limits=ReportLimits(max_points=10, max_hover_thumbnails=4), thumbnails=False)
    assert data["scatter"]["shown"] == 10 and data["scatter"]["total"] == 45
    shown = {p[5] for p in data["scatter"]["points"]}
    rarest = analyzed.bank.to_pandas().nsmallest(5, "likelihood")["sample_id"]
    assert set(rarest) <= shown


def test_report_is_self_contained_and_bounded(report_run):
    html = (report_run / "report.html").read_text()
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", html), "the report must load nothing from the network"
    assert "<script src" not in html and "<link" not in html
    size = len(html.encode())
    # 45 thumbnails for hover plus the galleries, well under the documented bound.
    assert 20_000 < size < 2_000_000


def test_attribute_breakdown_appears_for_metadata(analyzed):

    table = analyzed.bank.to_pandas()
    table["timeofday"] = np.where(table["sample_id"].str.startswith("night/"), "night", "day")
    bank = LikelihoodBank(table, analyzed.bank.meta)
    attributes = report_data(bank, thumbnails=False)["attributes"]
    assert [a["column"] for a in attributes] == ["timeofday"]
    assert set(attributes[0]["values"]) == {"day", "night"}


def _chromium(args, timeout=90):
    profile = Path(os.environ.get("TMPDIR", "/tmp")) / f"de-chromium-{os.getpid()}-{len(args)}"
    result = subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={profile}", *args], capture_output=True, text=True, timeout=timeout)
    shutil.rmtree(profile, ignore_errors=True)
    return result


@pytest.mark.subprocess
@pytest.mark.skipif(CHROMIUM is None, reason="no chromium on PATH (CI installs Debian's chromium; apt-get install chromium)")
def test_report_renders_in_headless_chromium(report_run):
    url = (report_run / "report.html").as_uri()
    dom = _chromium(["--window-size=1280,4200", "--dump-dom", url])
    body = re.search(r"<body([^>]*)>", dom.stdout)
    assert body, dom.stderr[-2000:]
    attrs = dict(re.findall(r'([\w-]+)="([^"]*)"', body.group(1)))
    assert attrs.get("data-status") == "ok", attrs.get("data-error")
    assert "data-error" not in attrs
    assert "Uncaught" not in dom.stderr
    drawn = set(attrs["data-drawn"].split(","))
    assert drawn == {"scatter", "histogram", "sizes", "weights", "galleries", "attributes", "skipped"}
    rects = json.loads(unescape(attrs["data-rects"]))
    assert "broken.jpg: not a recognised image format" in dom.stdout  # the skipped input is listed
    assert re.search(r"have L &lt; 0.5; under the chosen weights they hold \d+\.\d% of the total weight", dom.stdout)

    ARTIFACTS.mkdir(exist_ok=True)
    shot = ARTIFACTS / "report.png"
    result = _chromium(["--window-size=1280,4200", f"--screenshot={shot}", url])
    assert shot.is_file(), result.stderr[-2000:]
    pixels = np.asarray(Image.open(shot).convert("L"), dtype=np.float32)
    for name in ("scatter", "histogram", "sizes", "weights", "galleries"):
        left, top, width, height = (int(round(v)) for v in rects[name])
        region = pixels[top + 2 : top + height - 2, left + 2 : left + width - 2]
        assert region.size, name
        inked = float(np.mean(region < 200))
        assert inked > 0.002, f"{name} looks blank ({inked:.4%} inked pixels)"
    # The gallery shows photographs: a wide spread of grey levels, not flat fills.
    left, top, width, height = (int(round(v)) for v in rects["galleries"])
    assert pixels[top : top + height, left : left + width].std() > 30


@pytest.mark.subprocess
@pytest.mark.skipif(CHROMIUM is None, reason="no chromium on PATH (CI installs Debian's chromium; apt-get install chromium)")
def test_a_report_of_100000_samples_stays_small_and_opens_in_chromium_in_under_10_s(tmp_path):
    # #43: a fleet's bank is drawn from a seeded subset (the rarest always kept) while its counts
    # cover every sample; the page a user opens must stay small and quick at any N.
    import time

    from sklearn.datasets import make_blobs

    from datasetequity.pipeline import fit_bank

    X, _ = make_blobs(n_samples=[60_000, 30_000, 9_000, 1_000], n_features=32, random_state=0)
    fit_bank([f"frame-{i:06d}" for i in range(len(X))], X.astype(np.float32), tmp_path / "run", seed=0)
    assert main(["report", str(tmp_path / "run")]) == 0
    page = tmp_path / "run" / "report.html"
    assert page.stat().st_size < 20e6
    start = time.perf_counter()
    dom = _chromium(["--window-size=1280,4200", "--dump-dom", page.as_uri()])
    seconds = time.perf_counter() - start
    body = re.search(r"<body([^>]*)>", dom.stdout)
    assert body, dom.stderr[-2000:]
    attrs = dict(re.findall(r'([\w-]+)="([^"]*)"', body.group(1)))
    assert attrs.get("data-status") == "ok", attrs.get("data-error")
    assert {"scatter", "histogram", "sizes", "weights"} <= set(attrs["data-drawn"].split(","))
    assert "100,000" in dom.stdout or "100000" in dom.stdout  # the counts are over every sample, not the drawn subset
    assert seconds < 10, f"the report took {seconds:.1f} s to open"


def test_figures(analyzed, tmp_path):
    files = write_figures(analyzed.bank, tmp_path / "figs", folder=analyzed.out)
    names = {f.stem for f in files}
    assert names == {"projection", "likelihood_histogram", "cluster_sizes", "weight_curves", "gallery"}
    assert {f.suffix for f in files} == {".png", ".pdf"}
    for f in files:
        if f.suffix == ".png":
            image = np.asarray(Image.open(f).convert("L"))
            assert image.std() > 10, f.name
    assert main(["figures", str(analyzed.out), "--out", str(tmp_path / "cli")]) == 0


def test_analyze_writes_the_report(sample_folder, tmp_path):
    assert main(["analyze", str(sample_folder / "flower"), "--out", str(tmp_path / "r"), "--quiet"]) == 0
    assert (tmp_path / "r" / "report.html").is_file()
    assert main(["analyze", str(sample_folder / "flower"), "--out", str(tmp_path / "n"), "--quiet", "--no-report"]) == 0
    assert not (tmp_path / "n" / "report.html").exists()
