"""Rare objects inside common frames: per-object weights against frame-level ones, by training.

Composite scenes from real image content: each frame is a crop of one of six bundled photos
(scikit-learn's and scikit-image's), 5% of them darkened (rare *frames*, holding only common
objects), with four scikit-learn digits pasted in as boxes (white on black, 32-48 px). 2% of
the training digits are inverted (black on white): rare-looking *objects*, placed in ordinary
frames at random, so that no frame looks rare for them. The frames and their boxes are written
as a COCO set and read by the shipped command twice, with the shipped defaults:
``analyze --dataset coco`` (one likelihood per frame) and ``analyze --dataset coco --unit object``
(one per box, at context margins 0, 0.1 and 0.2; the default's rows are marked).

The task is per object (the box's pixels, 8x8 gray -> its digit), trained with the equity
benchmark's small CNN (benchmarks/equity/run.py, 20 epochs, Adam) under:
(a) no weights; (b) the frame-level weights (each box weighted by its frame's GFL weight);
(c) per-object weights (GFL of the object likelihood among all objects), and (c') of the
likelihood within the object's class, each at every margin, and at the default margin also with
the bank's data-chosen eta (``--tail-share``, ``eta_for_tail_share``: eta lowered from 0.1, never
below 0.01, until the objects with likelihood < 0.5 hold 25% or 50% of the total weight) and with the bank's other estimators' likelihoods
(``--likelihood combined``, the lower of the cluster and multiscale likelihoods, and ``cluster``,
the paper's |C_i| / max |C_j|); (d) the oracle (inverse kind frequency: the rare kind
holds half the weight). The test set is half plain, half inverted digits, in frames of their own.

Reported per method: common and rare accuracy, its share of the oracle's rare-accuracy gain,
its common accuracy against plain training's, the rare objects' share of the total weight and
the AUROC of the likelihood it weighs by for telling the rare objects. Means over seeds.

    python benchmarks/object_weights.py [--seeds 5] [--quick]

Writes benchmarks/results/object_weights.md and .json (object_weights-quick.* for --quick).
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent / "equity"))
from _common import machine, markdown_table, write_results  # noqa: E402
from run import _photos, train_and_test  # noqa: E402

from datasetequity.sources.objects import DEFAULT_CONTEXT_MARGIN  # noqa: E402
from datasetequity.weights import DEFAULT_ETA, DEFAULT_GAMMA, eta_for_tail_share, generalized_focal_weight  # noqa: E402

TAIL_SHARES = (0.25, 0.5)  # data-chosen eta (--tail-share): the share of the weight the objects with L < 0.5 hold
MARGINS = (0.0, 0.1, 0.2)  # context margins measured; the default's rows are marked
RARE_OBJECTS = 0.02
RARE_FRAMES = 0.05
PER_FRAME = 4
FRAME_SIZE = (256, 192)


def _background(photos, rng, dark: bool) -> np.ndarray:
    photo = photos[int(rng.integers(len(photos)))]
    h, w = photo.shape[:2]
    ch, cw = int(h * rng.uniform(0.4, 0.8)), int(w * rng.uniform(0.4, 0.8))
    top, left = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
    from PIL import Image

    crop = Image.fromarray((photo[top:top + ch, left:left + cw] * 255).astype(np.uint8)).resize(FRAME_SIZE, Image.BILINEAR)
    frame = np.asarray(crop, dtype=np.float64)
    return frame * 0.25 if dark else frame


def _digit_patch(digit: np.ndarray, size: int, inverted: bool) -> np.ndarray:
    from PIL import Image

    gray = Image.fromarray((digit / 16.0 * 255).astype(np.uint8)).resize((size, size), Image.BILINEAR)
    values = np.asarray(gray, dtype=np.float64)
    values = 255.0 - values if inverted else values
    return np.repeat(values[..., None], 3, axis=2)


def compose(digits: np.ndarray, inverted: np.ndarray, photos, rng, dark_share: float):
    """Frames (JPEG bytes) holding the digits ``PER_FRAME`` at a time, and each digit's frame
    index and box (x1, y1, x2, y2); the frames' rare (dark) flags."""
    order = rng.permutation(len(digits))
    frames, boxes, frame_of, dark = [], np.zeros((len(digits), 4)), np.zeros(len(digits), int), []
    cell_w, cell_h = FRAME_SIZE[0] // 2, FRAME_SIZE[1] // 2
    from PIL import Image

    for f, start in enumerate(range(0, len(order), PER_FRAME)):
        is_dark = bool(rng.random() < dark_share)
        frame = _background(photos, rng, is_dark)
        for slot, index in enumerate(order[start:start + PER_FRAME]):
            size = int(rng.integers(32, 49))
            left = (slot % 2) * cell_w + int(rng.integers(0, cell_w - size + 1))
            top = (slot // 2) * cell_h + int(rng.integers(0, cell_h - size + 1))
            frame[top:top + size, left:left + size] = _digit_patch(digits[index], size, bool(inverted[index]))
            boxes[index] = (left, top, left + size, top + size)
            frame_of[index] = f
        buffer = io.BytesIO()
        Image.fromarray(np.clip(frame, 0, 255).astype(np.uint8)).save(buffer, "JPEG", quality=90)
        frames.append(buffer.getvalue())
        dark.append(is_dark)
    return frames, boxes, frame_of, np.array(dark)


def box_pixels(frames, boxes, frame_of) -> torch.Tensor:
    """What the per-object model sees: each box's pixels, gray, 8x8, in [0, 1]."""
    from PIL import Image

    decoded = [Image.open(io.BytesIO(data)).convert("L") for data in frames]
    crops = [np.asarray(decoded[f].crop(tuple(int(v) for v in box)).resize((8, 8), Image.BILINEAR), dtype=np.float32) / 255.0
             for f, box in zip(frame_of, boxes)]
    return torch.tensor(np.stack(crops)[:, None])


def write_coco(folder: Path, frames, boxes, frame_of, labels) -> Path:
    images_dir = folder / "images"
    images_dir.mkdir(parents=True)
    images = []
    for f, data in enumerate(frames):
        (images_dir / f"{f:06d}.jpg").write_bytes(data)
        images.append({"id": f, "file_name": f"{f:06d}.jpg", "width": FRAME_SIZE[0], "height": FRAME_SIZE[1]})
    annotations = [{"id": int(i), "image_id": int(frame_of[i]), "category_id": int(labels[i]),
                    "bbox": [float(boxes[i, 0]), float(boxes[i, 1]), float(boxes[i, 2] - boxes[i, 0]), float(boxes[i, 3] - boxes[i, 1])],
                    "area": float((boxes[i, 2] - boxes[i, 0]) * (boxes[i, 3] - boxes[i, 1])), "iscrowd": 0} for i in range(len(labels))]
    data = {"images": images, "annotations": annotations, "categories": [{"id": d, "name": f"digit {d}"} for d in range(10)]}
    (folder / "instances.json").write_text(json.dumps(data))
    return images_dir


def _auroc(likelihood: np.ndarray, rare: np.ndarray) -> float:
    from sklearn.metrics import roc_auc_score

    return float(roc_auc_score(rare, -np.asarray(likelihood)))


def one_seed(seed: int, epochs: int, photos) -> tuple[list[dict], dict]:
    from sklearn.datasets import load_digits
    from sklearn.model_selection import train_test_split

    from datasetequity import LikelihoodBank
    from datasetequity.pipeline import analyze

    digits = load_digits()
    rng = np.random.default_rng(seed)
    train_idx, test_idx = train_test_split(np.arange(len(digits.target)), test_size=0.4, stratify=digits.target, random_state=seed)
    rare_train = rng.random(len(train_idx)) < RARE_OBJECTS
    rare_test = rng.permutation(len(test_idx)) < len(test_idx) // 2
    train = compose(digits.images[train_idx], rare_train, photos, rng, RARE_FRAMES)
    test = compose(digits.images[test_idx], rare_test, photos, rng, 0.0)
    y_train, y_test = digits.target[train_idx], digits.target[test_idx]
    timings = {}
    with tempfile.TemporaryDirectory() as tmp:
        images = write_coco(Path(tmp), train[0], train[1], train[2], y_train)
        options = {"dataset": "coco", "annotations": str(Path(tmp) / "instances.json")}
        start = time.perf_counter()
        frame_bank = analyze(images, Path(tmp) / "frames", dataset_options=options, progress=False).bank
        timings["frame_bank_s"] = time.perf_counter() - start
        object_tables = {}
        for margin in MARGINS:
            start = time.perf_counter()
            folder = Path(tmp) / f"objects-{margin:g}"
            bank = analyze(images, folder, dataset_options={**options, "unit": "object", "context_margin": margin}, progress=False).bank
            timings[f"object_bank_s_margin_{margin:g}"] = time.perf_counter() - start
            assert len(bank) == len(train_idx)
            object_tables[margin] = LikelihoodBank.load(folder).to_pandas().set_index("sample_id")
        frames_table = LikelihoodBank.load(Path(tmp) / "frames").to_pandas().set_index("sample_id")
    assert len(frame_bank) == len(train[0])
    ids = [str(i) for i in range(len(train_idx))]
    frame_likelihood = frames_table.loc[[str(f) for f in train[2]], "likelihood"].to_numpy(dtype=np.float64)
    oracle = np.where(rare_train, 0.5 / max(rare_train.mean(), 1e-9), 0.5 / (1 - rare_train.mean()))
    weigh = lambda p: generalized_focal_weight(p, eta=DEFAULT_ETA, gamma=DEFAULT_GAMMA)  # noqa: E731
    methods = [("(a) no weights", None, None), ("(b) frame-level weights", weigh(frame_likelihood), frame_likelihood)]
    for margin in MARGINS:
        shipped = " (default)" if margin == DEFAULT_CONTEXT_MARGIN else ""
        overall = object_tables[margin].loc[ids, "likelihood"].to_numpy(dtype=np.float64)
        in_class = object_tables[margin].loc[ids, "likelihood_in_class"].to_numpy(dtype=np.float64)
        methods += [(f"(c) per-object weights, margin {margin:g}{shipped}", weigh(overall), overall),
                    (f"(c') per-object within class, margin {margin:g}{shipped}", weigh(in_class), in_class)]
        if shipped:  # the same bank's other estimators' columns: what --likelihood NAME would weigh by
            for estimator in ("combined", "cluster"):
                values = object_tables[margin].loc[ids, f"likelihood_{estimator}"].to_numpy(dtype=np.float64)
                methods.append((f"(c) per-object weights, margin {margin:g}, --likelihood {estimator}", weigh(values), values))
        if shipped:  # the bank's own data-chosen eta (LikelihoodBank.eta_for_tail_share): a stronger curve
            for share in TAIL_SHARES:
                for label, values in (("(c) per-object weights", overall), ("(c') per-object within class", in_class)):
                    eta = eta_for_tail_share(values, share, gamma=DEFAULT_GAMMA)
                    methods.append((f"{label}, margin {margin:g}, --tail-share {share:g}",
                                    generalized_focal_weight(values, eta=eta, gamma=DEFAULT_GAMMA), values))
    methods.append(("(d) oracle", oracle, None))
    task = {"train": (box_pixels(train[0], train[1], train[2]), torch.tensor(y_train)),
            "test": (box_pixels(test[0], test[1], test[2]), torch.tensor(y_test)), "rare_test": rare_test, "n_classes": 10}
    rows = []
    for name, weights, likelihood in methods:
        row = train_and_test(task, name, weights, seed, epochs)
        row["rare_weight"] = float(weights[rare_train].sum() / weights.sum()) if weights is not None else float(rare_train.mean())
        row["auroc"] = _auroc(likelihood, rare_train) if likelihood is not None else float("nan")
        rows.append(row)
    extra = {"seed": seed, "rare_objects": int(rare_train.sum()), "objects": len(train_idx), "frames": len(train[0]),
             "dark_frames": int(train[3].sum()), "frames_with_a_rare_object": int(len(set(train[2][rare_train]))), **timings,
             "frame_auroc_of_dark_frames": _auroc(frames_table.loc[[str(f) for f in range(len(train[0]))], "likelihood"], train[3])}
    return rows, extra


def summarise(rows: list[dict]) -> list[dict]:
    names = list(dict.fromkeys(r["method"] for r in rows))
    mean = {n: {k: float(np.nanmean([r[k] for r in rows if r["method"] == n])) for k in ("common", "rare", "rare_weight", "auroc")}
            for n in names}
    plain, oracle = mean["(a) no weights"], mean["(d) oracle"]
    gain = oracle["rare"] - plain["rare"]
    out = []
    for n in names:
        m = mean[n]
        out.append({"method": n, **m, "share_of_gain": (m["rare"] - plain["rare"]) / gain if gain > 0 else float("nan"),
                    "common_delta": m["common"] - plain["common"]})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--quick", action="store_true", help="one seed, 5 epochs: a smoke run, not a result")
    args = parser.parse_args()
    seeds, epochs = (1, 5) if args.quick else (args.seeds, args.epochs)
    warnings.simplefilter("ignore", UserWarning)
    photos = _photos()
    start = time.perf_counter()
    rows, extras = [], []
    for seed in range(seeds):
        seed_rows, extra = one_seed(seed, epochs, photos)
        rows += seed_rows
        extras.append(extra)
        print(f"seed {seed}: " + ", ".join(f"{r['method']} rare {r['rare']:.3f} common {r['common']:.3f}" for r in seed_rows), flush=True)
    summary = summarise(rows)
    payload = {"machine": machine(), "seeds": seeds, "epochs": epochs, "rare_objects": RARE_OBJECTS, "rare_frames": RARE_FRAMES,
               "per_frame": PER_FRAME, "summary": summary, "rows": rows, "per_seed": extras, "seconds": time.perf_counter() - start}
    by = {r["method"]: r for r in summary}
    oracle_gain = by["(d) oracle"]["rare"] - by["(a) no weights"]["rare"]
    default = f"margin {DEFAULT_CONTEXT_MARGIN:g} (default)"
    plain, frame = by["(a) no weights"], by["(b) frame-level weights"]
    per_object, in_class = by[f"(c) per-object weights, {default}"], by[f"(c') per-object within class, {default}"]
    oracle_gain = by["(d) oracle"]["rare"] - plain["rare"]
    verdict = (f"With the default context margin ({DEFAULT_CONTEXT_MARGIN:g}), per-object weights win "
               f"**{per_object['share_of_gain']:.2f}** of the oracle's rare-object gain (+{oracle_gain:.3f}) at "
               f"{100 * per_object['common_delta']:+.1f} points of common accuracy; frame-level weights win "
               f"{frame['share_of_gain']:.2f} of it ({100 * frame['common_delta']:+.1f} points). Within class: "
               f"{in_class['share_of_gain']:.2f} ({100 * in_class['common_delta']:+.1f} points).")
    extra_rows = [[e["seed"], e["objects"], e["rare_objects"], e["frames"], e["frames_with_a_rare_object"], e["dark_frames"],
                   e["frame_auroc_of_dark_frames"], e["frame_bank_s"], *(e[f"object_bank_s_margin_{m:g}"] for m in MARGINS)] for e in extras]
    markdown = (
        "# Rare objects inside common frames: per-object against frame-level weights\n\n"
        f"Command: `{payload['machine']['command']}` on {payload['machine']['date']}, {payload['machine']['cpu_count']} cores; "
        f"{seeds} seeds, {epochs} epochs; {payload['seconds']:.0f} s.\n\n"
        f"Frames: crops of six bundled photos ({100 * RARE_FRAMES:.0f}% darkened: rare frames of common objects), {PER_FRAME} "
        f"scikit-learn digits per frame as boxes; {100 * RARE_OBJECTS:.0f}% of the training digits inverted (rare-looking "
        "objects in ordinary frames). Banks by the shipped `analyze` with its defaults on the COCO set the script writes: "
        "per frame, and with `--unit object`. The per-object model: the equity benchmark's small CNN on each box's 8x8 gray "
        "pixels. Weights: GFL η=0.1, γ=2 (shipped) of the likelihood named; oracle = inverse kind frequency. 'share of gain': "
        "rare-accuracy gain over no weights against the oracle's; 'common Δ': common accuracy minus no weights'; 'rare "
        "weight': the rare objects' share of the total training weight; AUROC: of the likelihood weighed by, for the rare "
        "objects. Means over seeds.\n\n"
        f"{verdict}\n\n"
        + markdown_table(["method", "common", "rare", "share of gain", "common Δ", "rare weight", "AUROC"],
                         [[r["method"], r["common"], r["rare"], r["share_of_gain"], r["common_delta"], f"{100 * r['rare_weight']:.1f}%",
                           "-" if np.isnan(r["auroc"]) else r["auroc"]] for r in summary])
        + "\n## Per seed\n\n"
        + markdown_table(["seed", "objects", "rare objects", "frames", "frames with a rare object", "dark frames",
                          "frame AUROC of dark frames", "frame bank s", *(f"object bank s, margin {m:g}" for m in MARGINS)], extra_rows)
    )
    json_path, md_path = write_results("object_weights-quick" if args.quick else "object_weights", payload, markdown)
    print(verdict)
    print(f"wrote {md_path} and {json_path}")


if __name__ == "__main__":
    main()
