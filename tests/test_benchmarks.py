"""Smoke tests of the benchmark scripts: they run and write well-formed results (no figure is asserted)."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_equity_quick_writes_well_formed_results(tmp_path):
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "equity" / "run.py"), "--quick", "--out", str(tmp_path)],
                            capture_output=True, text=True, timeout=900)  # about 100 s alone; far more on a shared machine
    assert result.returncode == 0, result.stderr[-3000:]
    payload = json.loads((tmp_path / "equity-quick.json").read_text())
    assert payload["settings"]["quick"] is True
    assert {r["method"] for r in payload["training"]} >= {"plain CE", "focal (γ=2)", "class-balanced (Cui 2019)", "GFL η=1 γ=5", "oracle style weights"}
    for row in payload["training"]:
        assert 0 <= row["common"] <= 1 and 0 <= row["rare"] <= 1 and row["worst"] == min(row["worst"], row["common"], row["rare"])
    assert all(0 <= r["auroc"] <= 1 for r in payload["likelihood_auroc"])
    text = (tmp_path / "equity-quick.md").read_text()
    assert "## 1. Do the likelihoods find the rare-style samples?" in text and "## 2. Training a small CNN" in text


def test_bank_speed_targets_say_met_or_missed_by_how_much():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import bank_speed
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))

    def run(kind, n, method, seconds, auroc=0.9, ari=None, rss=1.0):
        return {"kind": kind, "n": n, "method": method, "seconds": seconds, "auroc": auroc, "ari": ari, "peak_rss_gb": rss}

    groups = {
        ("planted", 5000, bank_speed.DEFAULT): [run("planted", 5000, bank_speed.DEFAULT, 10.0, auroc=0.95, ari=1.0)],
        ("planted", 5000, bank_speed.SKLEARN): [run("planted", 5000, bank_speed.SKLEARN, 40.0)],
        ("planted", 5000, bank_speed.ALL_POINTS): [run("planted", 5000, bank_speed.ALL_POINTS, 200.0, auroc=0.99, ari=1.0)],
        ("planted", 50000, bank_speed.DEFAULT): [run("planted", 50000, bank_speed.DEFAULT, 15.0)],
        ("planted", 50000, bank_speed.SKLEARN): [{"kind": "planted", "n": 50000, "method": bank_speed.SKLEARN, "error": "over the 3600 s budget"}],
        ("planted", 200000, bank_speed.DEFAULT): [run("planted", 200000, bank_speed.DEFAULT, 400.0, rss=2.0)],
    }
    rows = {row[0]: row[1:] for row in bank_speed._target_rows(groups)}
    assert rows[">= 5x scikit-learn's stack at 5,000 (planted)"][:2] == ["4.0x", "missed by 1.0x"]
    assert rows[">= 20x scikit-learn's stack at 50,000 (planted)"][1] == "met"  # > 240x: the stack ran out of budget
    assert rows["200,000 x 1280 <= 5 min and <= 4 GB"][1] == "missed"  # 400 s
    auroc = rows["AUROC no worse than every-point t-SNE at 5,000 (planted)"]
    assert auroc[:2] == ["0.950 against 0.990", "missed by 0.040"] and auroc[2]  # a miss says why
    assert rows["ARI no worse than every-point t-SNE at 5,000 (planted)"][1:] == ["met", ""]
    assert not any(key.endswith("(photos)") for key in rows)  # no photo runs: no photo targets
