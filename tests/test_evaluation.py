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
