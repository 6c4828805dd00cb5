"""select: pool images to label next, rare in the bank and spread out (issue #42)."""

import json
import shutil

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.distance import cdist
from sklearn.datasets import load_digits, make_blobs

from datasetequity import DatasetEquity, select
from datasetequity.cli import main
from datasetequity.demo import make_sample_folder
from datasetequity.selection import PRIORITY_FLOOR, class_budgets, pick_priority, pick_spread


def _greedy_by_hand(space, priority, budget, radius):
    """The selection rule written out with scipy's distances: each step takes the highest
    priority * min(1, distance to the nearest pick / radius), the lowest index on a tie."""
    chosen = []
    for _ in range(budget):
        if chosen:
            nearest = cdist(space, space[chosen]).min(axis=1)
        else:
            nearest = np.full(len(space), np.inf)
        gain = priority * np.minimum(1.0, nearest / radius)
        gain[chosen] = -1
        chosen.append(int(np.argmax(gain)))
    return chosen


def test_pick_spread_follows_the_rule_and_is_farthest_point_at_equal_priority():
    X, _ = make_blobs(400, centers=6, n_features=5, random_state=3)
    priority = np.random.default_rng(0).random(len(X))
    for radius in (0.5, 2.0, 8.0):
        order, spacing, nearest_pick = pick_spread(X, priority, 30, radius)
        assert order.tolist() == _greedy_by_hand(X, priority, 30, radius)
        # Each pick's spacing is its distance to the nearest earlier pick, named by position.
        full = cdist(X[order], X[order])
        for step in range(1, 30):
            assert spacing[step] == pytest.approx(full[step, :step].min(), rel=1e-4, abs=1e-4)
            assert full[step, nearest_pick[step]] == pytest.approx(spacing[step], rel=1e-4, abs=1e-4)
        assert np.isinf(spacing[0]) and nearest_pick[0] == -1
    # Equal priorities and a radius beyond every distance: k-center greedy (Gonzalez), the coreset rule.
    order, spacing, _ = pick_spread(X, np.ones(len(X)), 12, radius=1e9)
    covered = cdist(X, X[order[:1]]).min(axis=1)
    for step in range(1, 12):
        assert order[step] == int(np.argmax(covered))
        covered = np.minimum(covered, cdist(X, X[order[step:step + 1]])[:, 0])


def test_pick_spread_refuses_what_it_cannot_honour():
    X = np.random.default_rng(0).normal(size=(10, 3))
    with pytest.raises(ValueError, match=r"budget must be an integer in \[1, 10\], got 11"):
        pick_spread(X, np.ones(10), 11, 1.0)
    with pytest.raises(ValueError, match="priority must be 10 finite values"):
        pick_spread(X, np.r_[np.ones(9), np.nan], 3, 1.0)


def test_pick_priority_is_rarity_or_graded_novelty():
    priority = pick_priority([0.2, 1.0, 1.0, 0.9, 1.0], [1.0, 1.0, 1.5, 3.0, 0.1], novelty_threshold=1.0)
    assert priority.tolist() == pytest.approx([0.8, PRIORITY_FLOOR, 0.5, 1.0, PRIORITY_FLOOR])


@pytest.fixture(scope="module")
def digits_pool():
    """A bank of real digits with inverted ones at 1%, and a pool of the same world where 5% are
    inverted, the rarest of them repeated 30 times with faint noise (a rare scene filmed in a burst)."""
    X, y = load_digits(return_X_y=True)
    rng = np.random.default_rng(0)
    order = rng.permutation(len(X))
    base, pool = order[:1000], order[1000:]
    rare_base, rare_pool = rng.random(len(base)) < 0.01, rng.random(len(pool)) < 0.05
    bank = np.where(rare_base[:, None], 16 - X[base], X[base])
    pool_x = np.where(rare_pool[:, None], 16 - X[pool], X[pool])
    fitted = DatasetEquity(seed=0).fit(bank, sample_ids=[f"train{i}" for i in base])
    rarest = np.flatnonzero(rare_pool)[np.argmin(fitted.place(pool_x[rare_pool])["likelihood"])]
    burst = pool_x[rarest] + rng.normal(0, 0.05, (30, 64))
    pool_x = np.vstack([pool_x, burst])
    rare = np.r_[rare_pool, np.ones(30, dtype=bool)]
    ids = [f"pool{i}" for i in range(len(pool_x))]
    return fitted, pool_x, rare, ids


def test_select_fills_rare_regions_without_repeating_a_burst(digits_pool):
    fitted, pool_x, rare, ids = digits_pool
    picks = select(fitted, pool_x, 40, sample_ids=ids)
    assert picks["pick"].tolist() == list(range(1, 41))
    picked = np.isin(ids, picks["sample_id"])
    burst = np.zeros(len(ids), dtype=bool)
    burst[-30:] = True
    # The rare inverted digits are 8% of the pool (with the burst) and most of the picks; the burst gives one or two.
    assert rare[picked].mean() >= 0.4 > 0.08 * 4
    assert (picked & burst).sum() <= 2
    # Ranking by rarity alone (what a per-sample score gives) would spend the budget on the burst.
    placed = fitted.place(pool_x, sample_ids=ids)
    by_rarity = np.argsort(placed["likelihood"].to_numpy(), kind="stable")[:40]
    assert burst[by_rarity].sum() > 10
    # The columns say why: a rare pick names the training sample beside it, every later pick its nearest earlier one.
    first = picks.iloc[0]
    assert first["nearest_pick_id"] == "" and np.isinf(first["pick_spacing"])
    assert picks["nearest_pick_id"].iloc[1:].isin(picks["sample_id"]).all()
    rare_rows = picks[picks["likelihood"] < 0.5]
    assert rare_rows["reason"].str.startswith("rare region").all() and len(rare_rows)
    assert all(row.nearest_id in row.reason for row in rare_rows.itertuples())
    assert picks.attrs["radius"] == picks.attrs["fitted_spacing"] == placed.attrs["fitted_spacing"] > 0
    assert picks.attrs["novelty_threshold"] == placed.attrs["novelty_threshold"] > picks.attrs["radius"]
    from sklearn.neighbors import NearestNeighbors

    own, _ = NearestNeighbors(n_neighbors=2).fit(fitted.space_).kneighbors(fitted.space_)
    assert picks.attrs["fitted_spacing"] == pytest.approx(float(np.median(own[:, 1])), rel=1e-6)
    # Same inputs, same picks.
    assert select(fitted, pool_x, 40, sample_ids=ids)["sample_id"].tolist() == picks["sample_id"].tolist()


def test_select_refuses_bad_pools_by_name(digits_pool):
    fitted, pool_x, _, ids = digits_pool
    with pytest.raises(ValueError, match=f"budget {len(ids) + 1} is more than the pool's {len(ids)} images"):
        select(fitted, pool_x, len(ids) + 1, sample_ids=ids)
    with pytest.raises(ValueError, match="'pool0' appears more than once"):
        select(fitted, pool_x[:3], 2, sample_ids=["pool0", "pool1", "pool0"])
    broken = pool_x.copy()
    broken[5, 3] = np.nan
    with pytest.raises(ValueError, match="'pool5'"):
        select(fitted, broken, 2, sample_ids=ids)
    with pytest.raises(ValueError, match="new embeddings have 10 features, the fitted ones 64"):
        select(fitted, pool_x[:, :10], 2)
    with pytest.raises(ValueError, match="budget .* must be an integer >= 1, got 0"):
        select(fitted, pool_x, 0)
    with pytest.raises(ValueError, match="radius must be a positive number"):
        select(fitted, pool_x, 2, radius=0.0)
    with pytest.raises(TypeError, match="the pool given is embeddings"):
        select(fitted, pool_x, 2, batch_size=8)
    with pytest.raises(ValueError, match="3 paths for 5 pool embeddings"):
        select(fitted, pool_x[:5], 2, paths=["a", "b", "c"])


def test_select_command_writes_a_manifest_and_a_gallery(analyzed, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(analyzed.out, run)  # select keeps the pool's embeddings in the run's store
    pool = make_sample_folder(tmp_path / "pool", seed=5)
    assert main(["select", str(run), str(pool), "--budget", "5", "--out", str(tmp_path / "picks.csv"),
                 "--gallery", str(tmp_path / "picks.html"), "--quiet"]) == 0
    picks = pd.read_csv(tmp_path / "picks.csv", keep_default_na=False)
    assert len(picks) == 5 and picks["pick"].tolist() == [1, 2, 3, 4, 5]
    assert all((pool / p).is_file() for p in picks["path"])
    # The labelling tool's manifest holds the ids and paths, the gallery each pick and its nearest training image.
    page = (tmp_path / "picks.html").read_text()
    assert page.count("<img") == 10 and "data:image/jpeg;base64," in page
    # The same choice from the API, on the embeddings the command kept.
    assert main(["select", str(run), str(pool), "--budget", "5", "--out", str(tmp_path / "picks.json"), "--quiet"]) == 0
    again = json.loads((tmp_path / "picks.json").read_text())
    assert [r["sample_id"] for r in again] == picks["sample_id"].tolist()
    assert again[0]["pick_spacing"] is None  # inf has no JSON form
    assert main(["select", str(run), str(pool), "--budget", "500", "--out", str(tmp_path / "x.csv"), "--quiet"]) == 2
    assert "budget 500 is more than the pool's 45 images" in capsys.readouterr().err
    # A folder's images carry no class: --per-class names what is missing.
    assert main(["select", str(run), str(pool), "--budget", "5", "--per-class", "class", "--out", str(tmp_path / "x.csv"),
                 "--quiet"]) == 2
    assert "45 pool sample(s) have no 'class' to select per class by" in capsys.readouterr().err


def test_per_class_picks_each_class_its_share_as_alone(digits_pool):
    fitted, pool_x, rare, ids = digits_pool
    classes = np.where(np.arange(len(ids)) % 3 == 0, "car", np.where(np.arange(len(ids)) % 3 == 1, "person", "bike"))
    picks = select(fitted, pool_x, 20, sample_ids=ids, per_class=classes)
    shares = class_budgets(classes, 20)
    assert picks.attrs["class_budgets"] == shares and sum(shares.values()) == 20
    assert picks["class"].value_counts().to_dict() == {c: n for c, n in shares.items() if n}
    assert (np.diff(picks["gain"].to_numpy()) <= 0).all()  # across the classes, by gain
    space = fitted.space_of(pool_x)
    for name, count in shares.items():
        members = np.flatnonzero(classes == name)
        placed = fitted.place(pool_x, sample_ids=ids)
        priority = pick_priority(placed["likelihood"], placed["nn_distance"], placed.attrs["novelty_threshold"])
        alone, _, _ = pick_spread(space[members], priority[members], count, picks.attrs["radius"])
        mine = picks[picks["class"] == name]
        assert set(mine["sample_id"]) == {ids[m] for m in members[alone]}
        assert set(mine["nearest_pick_id"]) - {""} <= set(mine["sample_id"])  # spacing is measured within the class
    assert class_budgets(["a"] * 2 + ["b"] * 20, 10) == {"a": 1, "b": 9}
    assert class_budgets(["a"] * 2 + ["b"] * 3, 5) == {"a": 2, "b": 3}
    with pytest.raises(ValueError, match="3 classes for"):
        select(fitted, pool_x, 2, per_class=["a", "b", "c"])
    with pytest.raises(TypeError, match="per_class is a sequence"):
        select(fitted, pool_x, 2, per_class="class")
