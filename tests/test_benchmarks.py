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
