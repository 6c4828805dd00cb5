"""evaluate: a model's metric by appearance rarity, against pandas' own group means and a
bootstrap re-derived here, on a bank fitted on real digits with an inverted rare tenth."""

import json

import numpy as np
import pandas as pd
import pytest
from sklearn.datasets import load_digits

from datasetequity import DatasetEquity, evaluate
from datasetequity.cli import main


@pytest.fixture(scope="module")
def digits_bank():
    X, y = load_digits(return_X_y=True)
    X, y = X[:1790], y[:1790]  # ten bins of 179
    rare = np.random.default_rng(0).random(len(X)) < 0.1
    X = np.where(rare[:, None], 16.0 - X, X).astype(np.float32)
    ids = [f"d{i:04d}" for i in range(len(X))]
    # Raw pixels keep their magnitudes (normalize_embeddings=False, as the option's help advises for
    # them): the calibrated L then puts 90% of the inverted digits below 0.5, 5% of the others.
    model = DatasetEquity(clusters="skip", normalize_embeddings=False, seed=0).fit(X, sample_ids=ids)
    bank = model.to_bank(metadata=pd.DataFrame({"digit": y.astype(str)}))
    # A model that gets the rare (inverted) digits right less often.
    rng = np.random.default_rng(1)
    correct = np.where(rare, rng.random(len(X)) < 0.4, rng.random(len(X)) < 0.95).astype(int)
    better = np.where(rare, rng.random(len(X)) < 0.7, rng.random(len(X)) < 0.94).astype(int)
    return bank, pd.DataFrame({"sample_id": ids, "correct": correct}), pd.DataFrame({"sample_id": ids, "correct": better}), rare


def test_each_slice_is_pandas_mean_of_its_samples(digits_bank):
    bank, results, _, rare = digits_bank
    table = evaluate(bank, results, by="digit", bootstrap=0)
    joined = results.merge(bank.to_pandas(), on="sample_id")
    tail = joined["likelihood"] < 0.5
    by_name = table.set_index("slice")
    assert by_name.loc["all", "value"] == pytest.approx(joined["correct"].mean())
    assert by_name.loc["L < 0.5", "value"] == pytest.approx(joined.loc[tail, "correct"].mean())
    assert by_name.loc["L < 0.5", "n"] == tail.sum() and by_name.loc["L >= 0.5", "n"] == (~tail).sum()
    # Ten bins of equal counts, rarest first, covering every sample once.
    bins = table[table["kind"] == "bin"]
    assert len(bins) == 10 and bins["n"].sum() == len(results) and set(bins["n"]) == {179}
    ranked = joined.sort_values("likelihood", kind="stable")["correct"].to_numpy()
    np.testing.assert_allclose(bins["value"].to_numpy(), ranked.reshape(10, 179).mean(axis=1))
    # What it shows on this bank: the rare inverted digits fill the rarest bin and score lower there.
    assert bins["value"].iloc[0] < bins["value"].iloc[-1] - 0.3
    digits = joined.groupby("digit")["correct"].mean()
    for digit, value in digits.items():
        assert by_name.loc[f"digit={digit}", "value"] == pytest.approx(value)
    assert table.attrs["metric"] == "correct" and table.attrs["without_results"] == 0


def test_the_interval_is_the_percentile_bootstrap_and_the_comparison_is_paired(digits_bank):
    bank, results, better, _ = digits_bank
    table = evaluate(bank, results, compare=better, bootstrap=500, seed=3)
    row = table.set_index("slice").loc["L < 0.5"]
    joined = results.merge(better, on="sample_id", suffixes=("", "_b")).merge(bank.to_pandas(), on="sample_id")
    tail = joined[joined["likelihood"] < 0.5]
    assert row["difference"] == pytest.approx(tail["correct_b"].mean() - tail["correct"].mean())
    assert row["ci_low"] <= row["value"] <= row["ci_high"] and row["difference_ci_low"] <= row["difference"] <= row["difference_ci_high"]
    # The same seed draws the same resamples: the first slice (all) by hand.
    rng = np.random.default_rng(3)
    values = joined["correct"].to_numpy(dtype=float)
    means = values[rng.integers(0, len(values), size=(500, len(values)))].mean(axis=1)
    first = table.iloc[0]
    assert (first["ci_low"], first["ci_high"]) == pytest.approx((np.quantile(means, 0.025), np.quantile(means, 0.975)))
    # The weighted run lifts the tail: the paired interval excludes 0 there.
    assert row["difference_ci_low"] > 0


def test_ids_without_a_likelihood_are_named_and_runs_must_pair(digits_bank):
    bank, results, better, _ = digits_bank
    extra = pd.concat([results, pd.DataFrame({"sample_id": ["new-1"], "correct": [1]})])
    with pytest.raises(ValueError, match=r"1 sample id\(s\) of the predictions have no likelihood, e.g. \['new-1'\]"):
        evaluate(bank, extra)
    with pytest.raises(ValueError, match="a paired comparison needs the same samples"):
        evaluate(bank, results, compare=better.iloc[:-1])
    with pytest.raises(ValueError, match="none of the columns"):
        evaluate(bank, results.rename(columns={"correct": "accuracy"}))
    assert evaluate(bank, results.rename(columns={"correct": "accuracy"}), metric="accuracy", bootstrap=0).iloc[0]["n"] == 1790
    with pytest.raises(ValueError, match="given twice|twice"):
        evaluate(bank, pd.concat([results, results.iloc[:1]]))
    subset = evaluate(bank, results.iloc[:100], bootstrap=0)
    assert subset.attrs["without_results"] == 1690  # said, not hidden


def test_the_command_writes_the_table_for_a_run_folder(digits_bank, tmp_path, capsys):
    bank, results, better, _ = digits_bank
    bank.save(tmp_path / "run")
    results.to_csv(tmp_path / "plain.csv", index=False)
    better.to_parquet(tmp_path / "weighted.parquet", index=False)
    assert main(["evaluate", str(tmp_path / "run"), "--predictions", str(tmp_path / "plain.csv"), "--compare",
                 str(tmp_path / "weighted.parquet"), "--by", "digit", "--bootstrap", "200", "--out", str(tmp_path / "eval.json")]) == 0
    records = json.loads((tmp_path / "eval.json").read_text())
    expected = evaluate(bank, results, compare=better, by="digit", bootstrap=200)
    assert [r["slice"] for r in records] == expected["slice"].tolist()
    got = np.array([np.nan if r["difference"] is None else r["difference"] for r in records], dtype=float)
    np.testing.assert_allclose(got, expected["difference"].to_numpy(dtype=float))  # nan (an empty slice) as null
    assert "L < 0.5" in capsys.readouterr().out
    assert main(["evaluate", str(tmp_path / "run"), "--predictions", str(tmp_path / "plain.csv"), "--tail", "1.5",
                 "--out", str(tmp_path / "x.csv")]) == 2
    assert "tail must be a number in (0, 1)" in capsys.readouterr().err


# -- detection: COCO AP per rarity slice, against COCOeval run on the same images ----------------

def _coco_fixture(tmp_path):
    """A COCO ground truth of 24 images (1-3 boxes of 2 categories each) and two detectors' results:
    each box found with jitter and a score, some missed, some false alarms; the second detector
    better on the rare half of the images."""
    rng = np.random.default_rng(0)
    images, annotations, detections, better = [], [], [], []
    for image_id in range(1, 25):
        images.append({"id": image_id, "file_name": f"{image_id:04d}.jpg", "width": 640, "height": 480})
        for _ in range(int(rng.integers(1, 4))):
            x, y, w, h = (float(v) for v in (rng.uniform(0, 400), rng.uniform(0, 300), rng.uniform(30, 200), rng.uniform(30, 150)))
            category = int(rng.integers(1, 3))
            annotations.append({"id": len(annotations) + 1, "image_id": image_id, "category_id": category, "bbox": [x, y, w, h],
                                "area": w * h, "iscrowd": 0})
            for results, noise in ((detections, 14.0 if image_id <= 12 else 4.0), (better, 4.0)):
                if rng.random() < 0.85:
                    jitter = rng.normal(0, noise, 4)
                    results.append({"image_id": image_id, "category_id": category, "bbox": [x + jitter[0], y + jitter[1],
                                    max(5.0, w + jitter[2]), max(5.0, h + jitter[3])], "score": float(rng.uniform(0.3, 1.0))})
        for results in (detections, better):
            if rng.random() < 0.5:
                results.append({"image_id": image_id, "category_id": int(rng.integers(1, 3)), "bbox": [10.0, 10.0, 50.0, 40.0],
                                "score": float(rng.uniform(0.1, 0.9))})
    ground_truth = tmp_path / "instances.json"
    ground_truth.write_text(json.dumps({"images": images, "annotations": annotations,
                                        "categories": [{"id": 1, "name": "car"}, {"id": 2, "name": "person"}]}))
    (tmp_path / "detections.json").write_text(json.dumps(detections))
    (tmp_path / "better.json").write_text(json.dumps(better))
    # Images 1-12 are the rare ones (likelihood below 0.5), the rest common.
    likelihood = np.r_[np.linspace(0.05, 0.45, 12), np.linspace(0.55, 1.0, 12)]
    table = pd.DataFrame({"sample_id": [str(i) for i in range(1, 25)], "likelihood": likelihood})
    return ground_truth, table


def _cocoeval_ap(ground_truth, results_file, image_ids):
    import contextlib
    import io

    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    with contextlib.redirect_stdout(io.StringIO()):
        coco = COCO(str(ground_truth))
        evaluator = COCOeval(coco, coco.loadRes(str(results_file)), "bbox")
        evaluator.params.imgIds = image_ids
        evaluator.evaluate()
        evaluator.accumulate()
        evaluator.summarize()
    return evaluator.stats[0], evaluator.stats[1]


def test_detection_ap_per_slice_is_cocoevals_on_the_slices_images(tmp_path):
    pytest.importorskip("pycocotools", reason="the dev extra installs pycocotools")
    ground_truth, table = _coco_fixture(tmp_path)
    table.to_csv(tmp_path / "likelihoods.csv", index=False)
    out = evaluate(tmp_path / "likelihoods.csv", tmp_path / "detections.json", ground_truth=ground_truth,
                   compare=tmp_path / "better.json", bins=4).set_index("slice")
    expected = {"all": list(range(1, 25)), "L < 0.5": list(range(1, 13)), "L >= 0.5": list(range(13, 25))}
    bins = [name for name in out.index if name.startswith("bin ")]
    assert len(bins) == 4
    for number, name in enumerate(bins):
        expected[name] = list(range(1 + 6 * number, 7 + 6 * number))
    for name, image_ids in expected.items():
        ap, ap50 = _cocoeval_ap(ground_truth, tmp_path / "detections.json", image_ids)
        assert out.loc[name, "value"] == ap and out.loc[name, "ap50"] == ap50, name
        assert out.loc[name, "compare"] == _cocoeval_ap(ground_truth, tmp_path / "better.json", image_ids)[0], name
        assert out.loc[name, "n"] == len(image_ids)
    # The first detector's boxes are looser on the rare images: the slices show it, the better one closes it.
    assert out.loc["L < 0.5", "value"] < out.loc["L >= 0.5", "value"] - 0.1
    assert out.loc["L < 0.5", "difference"] > 0.1
    assert out.loc["all", "boxes"] == len(json.loads(ground_truth.read_text())["annotations"])


def test_detection_evaluation_refuses_by_name(tmp_path):
    pytest.importorskip("pycocotools", reason="the dev extra installs pycocotools")
    ground_truth, table = _coco_fixture(tmp_path)
    with pytest.raises(ValueError, match=r"2 ground-truth image id\(s\) have no likelihood, e.g. \['23', '24'\]"):
        evaluate(table.iloc[:22], tmp_path / "detections.json", ground_truth=ground_truth)
    stray = json.loads((tmp_path / "detections.json").read_text()) + [{"image_id": 99, "category_id": 1, "bbox": [0, 0, 9, 9],
                                                                       "score": 0.5}]
    (tmp_path / "stray.json").write_text(json.dumps(stray))
    with pytest.raises(ValueError, match=r"names 1 image id\(s\) that the ground truth does not hold, e.g. \['99'\]"):
        evaluate(table, tmp_path / "stray.json", ground_truth=ground_truth)
    stray[-1] = {"image_id": 1, "category_id": 1, "bbox": [0, 0, 9, 9], "score": float("nan")}
    with pytest.raises(ValueError, match=r"score must be a finite number, got nan"):
        evaluate(table, stray, ground_truth=ground_truth)
    with pytest.raises(ValueError, match="metric= and by="):
        evaluate(table, tmp_path / "detections.json", ground_truth=ground_truth, by="class")
    # Extra likelihood rows (images the ground truth lacks) are counted, not evaluated.
    extra = pd.concat([table, pd.DataFrame({"sample_id": ["500"], "likelihood": [0.3]})])
    assert evaluate(extra, tmp_path / "detections.json", ground_truth=ground_truth).attrs["without_results"] == 1


def test_evaluate_command_gives_coco_ap_by_rarity(tmp_path, capsys):
    pytest.importorskip("pycocotools", reason="the dev extra installs pycocotools")
    ground_truth, table = _coco_fixture(tmp_path)
    table.to_csv(tmp_path / "likelihoods.csv", index=False)
    assert main(["evaluate", str(tmp_path / "likelihoods.csv"), "--predictions", str(tmp_path / "detections.json"),
                 "--ground-truth", str(ground_truth), "--compare", str(tmp_path / "better.json"), "--bins", "2",
                 "--out", str(tmp_path / "ap.csv")]) == 0
    written = pd.read_csv(tmp_path / "ap.csv").set_index("slice")
    assert written.loc["L < 0.5", "value"] == pytest.approx(_cocoeval_ap(ground_truth, tmp_path / "detections.json",
                                                                         list(range(1, 13)))[0], abs=1e-12)
    shown = capsys.readouterr().out
    assert "ap50" in shown and "boxes" in shown and "COCO AP (bbox)" in shown
