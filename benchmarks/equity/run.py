"""Evidence benchmark: does appearance likelihood find rare-style samples, and does weighting help?

Data where the rare appearance is invisible to class labels:
- scikit-learn digits (real handwriting, balanced classes) with a rare *style* given to
  ``--rare`` (3%) of the training images: inverted ink, heavy blur, or low-contrast "night";
- a photo variant: 32x32 crops of six bundled real photos (scikit-learn's two, scikit-image's
  four), class = photo, with 3% of the training crops darkened to "night".
- bursts (``--styles burst``): 3 bursts of 20 jittered near-duplicate frames of rare scenes (a
  digit turned a quarter with a lifted black level), as rare scenes come in driving data; the
  rare half of the test set is other digits seen the same way.
The test set is half common, half rare style.

1. Likelihoods, computed without labels by our own pipeline, from raw pixels and from the
   default EfficientNet-Lite0 embeddings, for every projection, clustering and noise policy:
   AUROC of (1 - L) for finding the rare-style training samples.
2. Training a small CNN (>= 5 seeds) with: plain cross-entropy; focal loss; class-balanced
   weights (Cui et al. 2019); Generalized Focal Loss on the paper's grid (eta in {0.3, 0.5, 1, 3},
   gamma in {2, 5}) with the default pipeline's likelihoods; sampling by equity weight;
   inverse-likelihood weights; and the oracle that knows the style (upper bound).
   Reported: common-style, rare-style and worst-group (the lower of the two) test accuracy.

Run:  python benchmarks/equity/run.py --no-sweep   (the paper's grid and every estimator, seven tasks, 5 seeds: about
                                                   55 minutes on 2 cores; without --no-sweep section 1's sweep adds more)
      python benchmarks/equity/run.py --grid defaults --no-sweep   (the shipped defaults, about 30 minutes)
      --rewrite (with --grid's choice): write the Markdown again from the stored JSON, measuring nothing
      python benchmarks/equity/run.py --quick    (smoke run, about a minute)
      --styles burst --no-photos --merge: measure one task and keep the file's rows of the others.
Writes benchmarks/results/equity.md and equity.json (equity_defaults.* for --grid defaults,
equity-quick.* for --quick).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _common import RESULTS, machine, markdown_table  # noqa: E402

from datasetequity import DatasetEquity, generalized_focal_weight  # noqa: E402
from datasetequity.likelihood_estimators import neighbourhood_likelihoods  # noqa: E402
from datasetequity.projection import fit_pca  # noqa: E402
from datasetequity.torch import EquitySampler, EquityWeightedLoss  # noqa: E402

STYLES = ("invert", "blur", "night")
BURST = "burst"  # rare scenes as bursts of near-duplicate frames (burst_task)
# Rare kinds of another nature, for the likelihood benchmark (benchmarks/likelihoods.py):
# scattered (each rare image unlike the others: rotated a random quarter turn, or speckled),
# and bursts of jittered near-duplicate frames (driving data's rare scenes).
EXTRA_STYLES = ("rotate", "speckle")
# Rare kinds that driving data holds, for benchmarks/peers.py: partly covered objects (a gray
# occluder over a quarter of the digit), sun glare (a saturated bright spot) and motion blur
# (a horizontal smear).
DRIVING_STYLES = ("occlude", "glare", "motion")
GFL_GRID = [(eta, gamma) for eta in (0.3, 0.5, 1.0, 3.0) for gamma in (2.0, 5.0)]
PROJECTIONS = ("tsne3d", "tsne2d", "pca", "none")
CLUSTERINGS = (("dbscan", {}), ("hdbscan", {}))
POLICIES = ("singleton", "group", "nearest")


# ---- data ------------------------------------------------------------------------------------
def stylise_digits(images: np.ndarray, style: str, rng) -> np.ndarray:
    """images: (n, 8, 8) in [0, 16]."""
    from scipy.ndimage import gaussian_filter

    if style == "invert":
        return 16.0 - images
    if style == "blur":
        return np.stack([gaussian_filter(im, sigma=1.1) for im in images]) * 1.6
    if style == "rotate":
        turns = rng.integers(1, 4, size=len(images))
        return np.stack([np.rot90(im, k) for im, k in zip(images, turns)])
    if style == "speckle":
        mask = rng.random(images.shape) < 0.25
        return np.where(mask, rng.choice([0.0, 16.0], size=images.shape), images)
    if style == "occlude":  # a 4x4 gray occluder somewhere over the digit's 6x6 core
        out = images.copy()
        for image, (top, left) in zip(out, rng.integers(1, 4, size=(len(images), 2))):
            image[top:top + 4, left:left + 4] = 9.0
        return out
    if style == "glare":  # a saturated spot (sigma 1.2 px) at a random place
        yy, xx = np.mgrid[0:8, 0:8]
        centres = rng.uniform(1.5, 5.5, size=(len(images), 2))
        spots = np.exp(-((yy - centres[:, :1, None]) ** 2 + (xx - centres[:, 1:, None]) ** 2) / (2 * 1.2 ** 2))
        return np.clip(images + 24.0 * spots, 0, 16)
    if style == "motion":  # a 3-pixel horizontal smear
        from scipy.ndimage import uniform_filter1d

        return np.clip(uniform_filter1d(images, size=3, axis=2) * 1.3, 0, 16)
    # "night": low contrast, lifted black level, sensor noise
    return np.clip(images * 0.25 + 2.0 + rng.normal(0, 0.6, images.shape), 0, 16)


def stylise_photos(images: np.ndarray, rng) -> np.ndarray:
    """images: (n, 32, 32, 3) in [0, 1]: night = gamma-darkened, blue cast, noise."""
    x = images ** 2.2 * 0.35 * np.array([0.75, 0.85, 1.25])
    return np.clip(x + rng.normal(0, 0.015, x.shape), 0, 1)


_DIGITS: dict = {}


def _digits_variants(style: str):
    """All 1797 digits, plain and in ``style`` (the style's noise fixed once), with their embeddings cache."""
    if style not in _DIGITS:
        from sklearn.datasets import load_digits

        X, y = load_digits(return_X_y=True)
        X = X.reshape(-1, 8, 8).astype(np.float64)
        _DIGITS[style] = {"plain": X, "styled": stylise_digits(X, style, np.random.default_rng(1234)), "y": y, "embeddings": {}}
    return _DIGITS[style]


def digits_embeddings(style: str, which: str) -> np.ndarray:
    variants = _digits_variants(style)
    key = "plain" if which == "plain" else style
    if key not in _DIGITS.setdefault("_embedded", {}):
        _DIGITS["_embedded"][key] = efficientnet_embeddings(variants[which] / 16.0)
    return _DIGITS["_embedded"][key]


def digits_task(style: str, seed: int, rare_fraction: float, with_embeddings: bool = False):
    from sklearn.model_selection import train_test_split

    variants = _digits_variants(style)
    y = variants["y"]
    rng = np.random.default_rng(seed)
    train_idx, test_idx = train_test_split(np.arange(len(y)), test_size=0.4, stratify=y, random_state=seed)
    rare_train = rng.random(len(train_idx)) < rare_fraction
    rare_test = rng.permutation(len(test_idx)) < len(test_idx) // 2
    pick = lambda idx, rare: np.where(rare[:, None, None], variants["styled"][idx], variants["plain"][idx])  # noqa: E731
    Xtr, Xte = pick(train_idx, rare_train), pick(test_idx, rare_test)
    to_tensor = lambda a: torch.tensor(a[:, None] / 16.0, dtype=torch.float32)  # noqa: E731
    task = {"name": f"digits/{style}", "train": (to_tensor(Xtr), torch.tensor(y[train_idx])), "test": (to_tensor(Xte), torch.tensor(y[test_idx])),
            "rare_train": rare_train, "rare_test": rare_test, "raw": Xtr.reshape(len(Xtr), -1), "images": Xtr / 16.0, "n_classes": 10,
            "train_idx": train_idx, "test_idx": test_idx}
    if with_embeddings:
        plain, styled = digits_embeddings(style, "plain"), digits_embeddings(style, "styled")
        task["embeddings"] = np.where(rare_train[:, None], styled[train_idx], plain[train_idx])
    return task


def burst_frames(images: np.ndarray, seed: int, bursts: int = 3, frames: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Training images (n, 8, 8) in [0, 1] with ``bursts * frames`` of them replaced by bursts of
    jittered near-duplicate frames of rare scenes, as rare scenes come in driving data. Returns
    the images and the rare mask."""
    rng = np.random.default_rng(seed + 77)
    images = images.copy()
    rare = np.zeros(len(images), dtype=bool)
    slots = rng.permutation(len(images))[: bursts * frames].reshape(bursts, frames)
    for b in range(bursts):
        scene = rare_scene(images[slots[b, 0]], b)
        for slot in slots[b]:
            shifted = np.roll(scene, int(rng.integers(-1, 2)), axis=int(rng.integers(0, 2))) if rng.random() < 0.3 else scene
            images[slot] = np.clip(shifted + rng.normal(0, 0.04, scene.shape), 0, 1)
            rare[slot] = True
    return images, rare


def rare_scene(image: np.ndarray, burst: int) -> np.ndarray:
    """A rare scene: a digit turned a quarter (1-3 turns by burst) with a lifted black level."""
    return 0.25 + 0.75 * np.rot90(image, 1 + burst % 3)


def burst_task(seed: int, bursts: int = 3, frames: int = 20) -> dict:
    """Digits whose rare training images are 3 bursts of 20 near-duplicate frames (about 5%); the
    rare half of the test set is other digits seen the same way (turned, lifted black level)."""
    task = digits_task("invert", seed, 0.0)  # the split every digit task uses, no rare style yet
    images, rare = burst_frames(task["images"], seed, bursts, frames)
    test = task["test"][0].numpy()[:, 0].astype(np.float64)
    # digits_task inverted the rare half of the test set (16 - x, exact in float): undo it, then
    # give those digits one of the rare scenes' looks.
    rng = np.random.default_rng(seed + 78)
    for row in np.flatnonzero(task["rare_test"]):
        scene = rare_scene(1.0 - test[row], int(rng.integers(bursts)))
        test[row] = np.clip(scene + rng.normal(0, 0.04, scene.shape), 0, 1)
    to_tensor = lambda a: torch.tensor(a[:, None], dtype=torch.float32)  # noqa: E731
    return {**task, "name": "digits/burst", "train": (to_tensor(images), task["train"][1]), "test": (to_tensor(test), task["test"][1]),
            "rare_train": rare, "raw": (images * 16).reshape(len(images), -1), "images": images}


def _photos():
    from skimage import data
    from sklearn.datasets import load_sample_image

    photos = [load_sample_image("china.jpg"), load_sample_image("flower.jpg")]
    photos += [getattr(data, name)() for name in ("astronaut", "coffee", "chelsea", "rocket")]
    return [np.asarray(p[..., :3], dtype=np.float64) / 255.0 for p in photos]


def photo_task(seed: int, rare_fraction: float, per_class: int = 150):
    from PIL import Image

    rng = np.random.default_rng(seed)
    crops, labels = [], []
    for c, photo in enumerate(_photos()):
        h, w = photo.shape[:2]
        for _ in range(per_class):
            size = int(rng.integers(min(h, w) // 4, min(h, w) // 2))
            top, left = rng.integers(0, h - size), rng.integers(0, w - size)
            crop = Image.fromarray((photo[top : top + size, left : left + size] * 255).astype(np.uint8)).resize((32, 32), Image.BILINEAR)
            crops.append(np.asarray(crop, dtype=np.float64) / 255.0)
            labels.append(c)
    X, y = np.stack(crops), np.array(labels)
    order = rng.permutation(len(X))
    X, y = X[order], y[order]
    n_train = int(0.6 * len(X))
    Xtr, Xte, ytr, yte = X[:n_train], X[n_train:], y[:n_train], y[n_train:]
    rare_train = rng.random(n_train) < rare_fraction
    rare_test = rng.permutation(len(Xte)) < len(Xte) // 2
    Xtr = np.where(rare_train[:, None, None, None], stylise_photos(Xtr, rng), Xtr)
    Xte = np.where(rare_test[:, None, None, None], stylise_photos(Xte, rng), Xte)
    to_tensor = lambda a: torch.tensor(a.transpose(0, 3, 1, 2), dtype=torch.float32)  # noqa: E731
    return {"name": "photos/night", "train": (to_tensor(Xtr), torch.tensor(ytr)), "test": (to_tensor(Xte), torch.tensor(yte)),
            "rare_train": rare_train, "rare_test": rare_test, "raw": Xtr.reshape(n_train, -1), "images": Xtr, "n_classes": 6}


# ---- likelihoods ---------------------------------------------------------------------------------
_BACKEND = None
CACHE = Path(__file__).resolve().parents[1] / ".cache"  # benchmarks/.cache (git-ignored)


def efficientnet_embeddings(images: np.ndarray) -> np.ndarray:
    """Default-backend embeddings of in-memory images (gray (n, h, w) or RGB (n, h, w, 3) in [0, 1])."""
    global _BACKEND
    from PIL import Image

    from datasetequity.embedding import EfficientNetLite0

    # Eager PyTorch, pinned: every results file built on these embeddings (equity, likelihoods, peers,
    # separability, weight_strength, ...) was measured with it; ONNX Runtime, the CPU default since,
    # gives cosine >= 0.9999 but not the same bits, and these files measure the estimators, not the runtime.
    _BACKEND = _BACKEND or EfficientNetLite0(runtime="torch")
    # Cached on disk by the images' content and the model id (model, preprocessing, checkpoint
    # digest), so the benchmarks that share these images embed them once.
    import hashlib

    digest = hashlib.blake2b(np.ascontiguousarray(images, dtype=np.float64).tobytes() + _BACKEND.model_id.encode(), digest_size=12).hexdigest()
    cached = CACHE / f"embeddings-{digest}.npy"
    if cached.is_file():
        return np.load(cached, allow_pickle=False)
    out = []
    for start in range(0, len(images), 64):
        chunk = images[start : start + 64]
        batch = []
        for im in chunk:
            pixels = (np.clip(im, 0, 1) * 255).astype(np.uint8)
            pil = Image.fromarray(pixels).convert("RGB")
            batch.append(_BACKEND.preprocess(pil))
        out.append(_BACKEND.embed(np.stack(batch)))
    embeddings = np.vstack(out)
    CACHE.mkdir(parents=True, exist_ok=True)
    partial = cached.with_suffix(f".{os.getpid()}.npy")
    np.save(partial, embeddings, allow_pickle=False)
    os.replace(partial, cached)
    return embeddings


def likelihood_sweep(features: dict, rare: np.ndarray, seed: int) -> list[dict]:
    from sklearn.metrics import roc_auc_score

    rows = []
    for feature_name, X in features.items():
        for projection in PROJECTIONS:
            points = None
            for method, options in CLUSTERINGS:
                for policy in POLICIES:
                    model = DatasetEquity(projection=projection, cluster=method, noise_policy=policy, seed=seed, clusters="fit", **options)
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        if points is None:
                            model.fit(X)
                            points = model.coordinates_
                        else:  # same projection: reuse its points, refit only the clustering
                            model = DatasetEquity(projection="none", cluster=method, noise_policy=policy, seed=seed, clusters="fit", **options).fit(points)
                    rows.append({"features": feature_name, "projection": projection, "clustering": method, "noise_policy": policy,
                                 "auroc": float(roc_auc_score(rare, 1 - model.likelihood_)) if rare.any() else float("nan"),
                                 "mean_l_rare": float(model.likelihood_[rare].mean()), "mean_l_common": float(model.likelihood_[~rare].mean()),
                                 "clusters": int(model.n_clusters_), "noise": float(model.noise_fraction_)})
    return rows


# ---- training ------------------------------------------------------------------------------------
def make_net(channels: int, size: int, n_classes: int) -> nn.Module:
    return nn.Sequential(
        nn.Conv2d(channels, 16, 3, padding=1), nn.ReLU(), nn.Conv2d(16, 32, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
        nn.Conv2d(32, 32, 3, padding=1), nn.ReLU(), nn.AdaptiveAvgPool2d(2 if size <= 8 else 4), nn.Flatten(),
        nn.Linear(32 * (4 if size <= 8 else 16), 64), nn.ReLU(), nn.Linear(64, n_classes),
    )


def class_balanced_weights(y: np.ndarray, beta: float = 0.999) -> np.ndarray:
    """Cui et al. 2019: w_c = (1 - beta) / (1 - beta^n_c), normalised to mean 1 over samples."""
    counts = np.bincount(y)
    w_class = (1 - beta) / (1 - beta ** counts)
    w = w_class[y]
    return w / w.mean()


def train_and_test(task, method: str, weights: np.ndarray | None, seed: int, epochs: int, sampler_weights=None, focal=False,
                   per_sample: bool = False) -> dict:
    """Train the small CNN and test it: common and rare accuracy (and, with ``per_sample``, the
    test images' correctness, ``correct``)."""
    torch.manual_seed(seed)
    Xtr, ytr = task["train"]
    Xte, yte = task["test"]
    net = make_net(Xtr.shape[1], Xtr.shape[-1], task["n_classes"])
    optimiser = torch.optim.Adam(net.parameters(), lr=2e-3)
    criterion = EquityWeightedLoss(nn.CrossEntropyLoss(reduction="none"))
    w_all = torch.ones(len(ytr)) if weights is None else torch.as_tensor(weights, dtype=torch.float32)
    generator = torch.Generator().manual_seed(seed)
    n = len(ytr)
    for epoch in range(epochs):
        if sampler_weights is not None:
            sampler = EquitySampler(sampler_weights, num_samples=n, seed=seed)
            sampler.set_epoch(epoch)
            order = torch.tensor(list(sampler))
        else:
            order = torch.randperm(n, generator=generator)
        for start in range(0, n, 64):
            idx = order[start : start + 64]
            logits = net(Xtr[idx])
            if focal:
                p_true = logits.softmax(1).gather(1, ytr[idx, None])[:, 0].detach()
                loss = criterion(logits, ytr[idx], weights=(1 - p_true) ** 2.0)
            else:
                loss = criterion(logits, ytr[idx], weights=w_all[idx])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
    with torch.no_grad():
        correct = (net(Xte).argmax(1) == yte).numpy()
    rare = task["rare_test"]
    common_acc, rare_acc = float(correct[~rare].mean()), float(correct[rare].mean())
    result = {"method": method, "seed": seed, "common": common_acc, "rare": rare_acc, "worst": min(common_acc, rare_acc)}
    return {**result, "correct": correct.astype(int)} if per_sample else result


# GFL on the other estimators' likelihoods: the paper's setting, and stronger ones (a lower eta
# lets the rarest sample weigh up to (eta + 1) / eta times the commonest).
ESTIMATOR_GRID = [(1.0, 5.0), (0.3, 5.0), (0.1, 2.0)]


def methods(task, likelihood: np.ndarray, quick: bool, others: dict | None = None):
    ytr = task["train"][1].numpy()
    rare = task["rare_train"]
    oracle = np.where(rare, (~rare).sum() / max(rare.sum(), 1), 1.0)
    inverse = 1.0 / likelihood
    out = [("plain CE", None, None, False), ("focal (γ=2)", None, None, True),
           ("class-balanced (Cui 2019)", class_balanced_weights(ytr), None, False)]
    grid = [(1.0, 5.0)] if quick else GFL_GRID + [(0.1, 2.0)]
    out += [(f"GFL η={eta:g} γ={gamma:g}", generalized_focal_weight(likelihood, eta=eta, gamma=gamma), None, False) for eta, gamma in grid]
    for name, values in (others or {}).items():
        out += [(f"GFL η={eta:g} γ={gamma:g} on {name}", generalized_focal_weight(values, eta=eta, gamma=gamma), None, False)
                for eta, gamma in ESTIMATOR_GRID]
    if not quick:
        out += [("equity sampling (η=1 γ=5)", None, generalized_focal_weight(likelihood, eta=1.0, gamma=5.0), False),
                ("inverse likelihood", inverse / inverse.mean(), None, False)]
    out += [("oracle style weights", oracle / oracle.mean(), None, False)]
    return out


def estimator_label(name: str) -> str:
    """An estimator's name in the tables: '(auto)' marks the columns made from the default fit's
    clusters (its t-SNE picture, --cluster auto), which the paper's DBSCAN rows are not."""
    from datasetequity.likelihood_estimators import reads_clusters

    return f"{name} (auto)" if reads_clusters(name) else name


def default_methods(task, default, paper, unnormalised_multiscale):
    """--grid defaults: the shipped defaults against the paper's pipeline, the other estimators and
    the previous default (multiscale without normalisation)."""
    from datasetequity.presets import PRESETS

    tuned, paper_weights = PRESETS["tuned"], PRESETS["paper"]
    eta, gamma = tuned["eta"], tuned["gamma"]
    rare = task["rare_train"]
    oracle = np.where(rare, (~rare).sum() / max(rare.sum(), 1), 1.0)
    ytr = task["train"][1].numpy()
    out = [("plain CE", None, None, False), ("focal (γ=2)", None, None, True),
           ("class-balanced (Cui 2019)", class_balanced_weights(ytr), None, False),
           (f"the default: GFL η={eta:g} γ={gamma:g} on {default.likelihood}", generalized_focal_weight(default.likelihood_, eta=eta, gamma=gamma),
            None, False),
           (f"the paper's (--defaults paper): GFL η={paper_weights['eta']:g} γ={paper_weights['gamma']:g} on cluster (DBSCAN)",
            generalized_focal_weight(paper.likelihood_, eta=paper_weights["eta"], gamma=paper_weights["gamma"]), None, False),
           (f"GFL η={eta:g} γ={gamma:g} on cluster (DBSCAN)", generalized_focal_weight(paper.likelihood_, eta=eta, gamma=gamma), None, False)]
    for name in ("cluster", "density", "multiscale", "groups", "multiscale_groups", "combined"):
        if name == default.likelihood:
            continue
        out.append((f"GFL η={eta:g} γ={gamma:g} on {estimator_label(name)}",
                    generalized_focal_weight(default.likelihoods_[name], eta=eta, gamma=gamma), None, False))
    out += [(f"GFL η={eta:g} γ={gamma:g} on multiscale, not normalised (the default two rounds ago)",
             generalized_focal_weight(unnormalised_multiscale, eta=eta, gamma=gamma), None, False),
            (f"equity sampling (η={eta:g} γ={gamma:g}, {default.likelihood})", None, generalized_focal_weight(default.likelihood_, eta=eta, gamma=gamma), False),
            ("oracle style weights", oracle / oracle.mean(), None, False)]
    return out


# ---- main -----------------------------------------------------------------------------------------
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one style, 2 seeds, raw-pixel likelihoods, 5 methods")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--rare", type=float, default=0.03, help="rare-style share of the training set")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--no-sweep", dest="sweep", action="store_false",
                        help="skip section 1's projection x clustering x policy sweep (benchmarks/likelihoods.py measures the estimators)")
    parser.add_argument("--styles", nargs="+", default=None, choices=STYLES + EXTRA_STYLES + (BURST,),
                        help=f"digit styles (default: {' '.join(STYLES + EXTRA_STYLES + (BURST,))})")
    parser.add_argument("--no-photos", dest="photos", action="store_false", help="leave out the night-photos task")
    parser.add_argument("--merge", action="store_true",
                        help="keep the results file's rows of the tasks this run does not measure (add a task without rerunning the others)")
    parser.add_argument("--rewrite", action="store_true",
                        help="measure nothing: write the Markdown again from the stored JSON (of --grid's file)")
    parser.add_argument("--grid", choices=("full", "defaults"), default="full",
                        help="full: the paper's GFL grid and every estimator (writes equity.md); defaults: the shipped "
                             "defaults against the paper's pipeline and each estimator (writes equity_defaults.md)")
    args = parser.parse_args()
    if args.rewrite:
        import json

        stored = json.loads((args.out / f"{_results_name(args)}.json").read_text())
        args.merged, args.rare = stored.get("merged", []), stored["settings"]["rare_fraction"]
        write(args, stored["likelihood_runs"], stored["training_runs"], stored["seconds"], stored["settings"]["seeds"],
              stored["settings"]["epochs"], echo=False, machine_info=stored["machine"])
        return
    torch.set_num_threads(2)
    seeds = list(range(2 if args.quick else args.seeds))
    epochs = 8 if args.quick else args.epochs
    styles = args.styles or (STYLES[:1] if args.quick else STYLES + EXTRA_STYLES + (BURST,))
    tasks = [("digits", s) for s in styles] + ([] if args.quick or not args.photos else [("photos", "night")])
    started = time.perf_counter()
    auroc_rows, train_rows, timing = [], [], {}
    args.merged = []
    if args.merge:
        auroc_rows, train_rows, args.merged = _merged(args, {f"{kind}/{style}" for kind, style in tasks})
    for kind, style in tasks:
        for seed in seeds:
            t0 = time.perf_counter()
            rare_share = 0.02 if style in EXTRA_STYLES else args.rare
            if style == BURST:
                task = burst_task(seed)
            elif kind == "digits":
                task = digits_task(style, seed, rare_share, with_embeddings=not args.quick)
            else:
                task = photo_task(seed, rare_share)
            features = {"raw pixels": task["raw"]}
            if not args.quick:
                features["efficientnet-lite0"] = task["embeddings"] if "embeddings" in task else efficientnet_embeddings(task["images"])
            timing.setdefault("embed", 0.0)
            timing["embed"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            if args.sweep and seed < (1 if args.quick else 2):
                for row in likelihood_sweep(features, task["rare_train"], seed):
                    auroc_rows.append({"task": task["name"], "seed": seed, **row})
            # The likelihood a user gets by default: the default pipeline on the default embeddings.
            default_features = features.get("efficientnet-lite0", features["raw pixels"])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                default = DatasetEquity(seed=seed, clusters="fit").fit(default_features)  # as analyze fits it
            timing["likelihood"] = timing.get("likelihood", 0.0) + time.perf_counter() - t0
            t0 = time.perf_counter()
            from sklearn.metrics import roc_auc_score

            # GFL on every estimator the default fit computed, beside the chosen one (whose rows are the main grid's)
            others = ({estimator_label(k): v for k, v in default.likelihoods_.items() if k != default.likelihood}
                      if not args.quick else {})
            aurocs = {k: float(roc_auc_score(task["rare_train"], 1 - v)) for k, v in default.likelihoods_.items()}
            if args.grid == "defaults":
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    paper = DatasetEquity.from_preset("paper", seed=seed).fit(default_features)
                aurocs["paper"] = float(roc_auc_score(task["rare_train"], 1 - paper.likelihood_))
                # the previous default's likelihood: multiscale in the PCA space of the embeddings as they are
                _, unnormalised = fit_pca(np.asarray(default_features, np.float32), 50, seed, normalize=False)
                previous = neighbourhood_likelihoods(unnormalised, seed=seed).multiscale
                aurocs["previous"] = float(roc_auc_score(task["rare_train"], 1 - previous))
                chosen = default_methods(task, default, paper, previous)
            else:
                chosen = methods(task, default.likelihood_, args.quick, others)
            for name, weights, sampler_weights, focal in chosen:
                row = train_and_test(task, name, weights, seed, epochs, sampler_weights, focal)
                train_rows.append({"task": task["name"], "likelihood_from": "efficientnet-lite0" if not args.quick else "raw pixels",
                                   "default_likelihood": default.likelihood, "default_auroc": aurocs[default.likelihood], **{f"auroc_{k}": v for k, v in aurocs.items()}, **row})
            timing["train"] = timing.get("train", 0.0) + time.perf_counter() - t0
            print(f"{task['name']} seed {seed} done ({time.perf_counter() - started:.0f}s)", flush=True)
            write(args, auroc_rows, train_rows, timing, seeds, epochs, echo=False)  # a stopped run keeps what it measured
    write(args, auroc_rows, train_rows, timing, seeds, epochs)


def _results_name(args) -> str:
    return "equity-quick" if args.quick else ("equity_defaults" if args.grid == "defaults" else "equity")


def _merged(args, measured: set) -> tuple[list, list, list]:
    """The stored rows of the tasks this run does not measure, and the earlier commands they came from."""
    import json

    path = args.out / f"{_results_name(args)}.json"
    if not path.exists():
        return [], [], []
    stored = json.loads(path.read_text())
    kept = sorted({r["task"] for r in stored["training_runs"]} - measured)
    earlier = stored.get("merged", []) + [{"command": stored["machine"]["command"], "date": stored["machine"]["date"],
                                           "seconds": stored["seconds"], "tasks": kept}]
    earlier = [e for e in earlier if set(e["tasks"]) & set(kept)]
    for entry in earlier:
        entry["tasks"] = [t for t in entry["tasks"] if t in kept]
    return ([r for r in stored["likelihood_runs"] if r["task"] in kept], [r for r in stored["training_runs"] if r["task"] in kept], earlier)


def _aggregate(rows, keys, metrics):
    groups: dict[tuple, list] = {}
    for row in rows:
        groups.setdefault(tuple(row[k] for k in keys), []).append(row)
    out = []
    for key, members in groups.items():
        entry = dict(zip(keys, key))
        for m in metrics:
            values = np.array([r[m] for r in members], dtype=float)
            entry[m], entry[m + "_std"] = float(np.nanmean(values)), float(np.nanstd(values))
        entry["n"] = len(members)
        out.append(entry)
    return out


def write(args, auroc_rows, train_rows, timing, seeds, epochs, echo=True, machine_info: dict | None = None) -> None:
    auroc = _aggregate(auroc_rows, ["task", "features", "projection", "clustering", "noise_policy"], ["auroc", "mean_l_rare", "mean_l_common", "noise"])
    estimators = [k for k in ("calibrated", "cluster", "density", "multiscale", "groups", "multiscale_groups", "combined", "lof", "global",
                              "frequency", "paper", "previous")
                  if train_rows and f"auroc_{k}" in train_rows[0]]
    training = _aggregate(train_rows, ["task", "method"], ["common", "rare", "worst", "default_auroc"] + [f"auroc_{k}" for k in estimators])
    payload = {"machine": machine_info or machine(), "settings": {"seeds": seeds, "epochs": epochs, "rare_fraction": args.rare, "quick": args.quick},
               "seconds": timing, "merged": args.merged, "likelihood_auroc": auroc, "training": training, "likelihood_runs": auroc_rows, "training_runs": train_rows}
    sweep = bool(auroc)
    lines = [
        "# Evidence: appearance likelihood and loss weighting on rare styles\n",
        f"Command: `{payload['machine']['command']}` on {payload['machine']['date']}, {payload['machine']['cpu_count']} cores; "
        f"datasetequity {payload['machine']['versions']['datasetequity']}, torch {payload['machine']['versions'].get('torch')}. "
        f"Rare style on {args.rare:.0%} of the training images (2% for {', '.join(EXTRA_STYLES)}; burst: 3 bursts of 20 near-duplicate "
        "frames, 5.6%); test sets half common, half rare. "
        f"Seeds {seeds}, {epochs} epochs. Time: " + ", ".join(f"{k} {v:.0f}s" for k, v in timing.items()) + "."
        + "".join(f" Rows of {', '.join(e['tasks'])} kept from an earlier run (`{e['command']}`, {e['date']})." for e in args.merged) + "\n",
        "## 1. Do the likelihoods find the rare-style samples? (AUROC of 1 - L, mean over seeds)\n",
        "Best settings per task and features, and the default setting (tsne3d + dbscan + singleton):\n" if sweep else
        "Not swept in this run (--no-sweep): benchmarks/results/likelihoods.md measures every estimator, projection and "
        "clustering on these kinds and more; each task below gives the default pipeline's AUROC per estimator.\n",
    ]
    best_rows = []
    for task in sorted({r["task"] for r in auroc}) if sweep else []:
        for features in sorted({r["features"] for r in auroc if r["task"] == task}):
            subset = [r for r in auroc if r["task"] == task and r["features"] == features]
            best = max(subset, key=lambda r: r["auroc"])
            default = next(r for r in subset if (r["projection"], r["clustering"], r["noise_policy"]) == ("tsne3d", "dbscan", "singleton"))
            best_rows.append([task, features, f"{best['projection']} + {best['clustering']} + {best['noise_policy']}", best["auroc"], default["auroc"],
                              default["mean_l_rare"], default["mean_l_common"]])
    if sweep:
        lines.append(markdown_table(["task", "features", "best setting", "best AUROC", "default AUROC", "default mean L rare", "default mean L common"], best_rows))
        lines.append("\nEvery setting (AUROC ± std over seeds):\n")
        lines.append(markdown_table(["task", "features", "projection", "clustering", "noise policy", "AUROC", "±", "noise"],
                                    [[r["task"], r["features"], r["projection"], r["clustering"], r["noise_policy"], r["auroc"], r["auroc_std"], r["noise"]] for r in auroc]))
    lines.append("\n## 2. Training a small CNN (test accuracy, mean ± std over seeds)\n")
    if args.grid == "defaults":
        chosen = sorted({r.get("default_likelihood", "cluster") for r in train_rows})
        lines.append(f"Likelihoods of the shipped defaults (`DatasetEquity()`: {', '.join(chosen)} on normalised embeddings; its other "
                     "columns for the other estimators, multiscale_groups the default before calibrated), of the paper's pipeline (`DatasetEquity.from_preset('paper')`: 3-D t-SNE, "
                     "DBSCAN, cluster likelihood; 'paper' below) and of the default two rounds ago (multiscale without normalisation; "
                     "'previous' below), "
                     "on EfficientNet-Lite0 embeddings; the oracle knows the style labels.\n")
    else:
        chosen = sorted({r.get("default_likelihood", "cluster") for r in train_rows})  # runs before the field: cluster
        lines.append("GFL rows without 'on', sampling and inverse-likelihood use the likelihood the default pipeline chose "
                     f"(`DatasetEquity()`: {', '.join(chosen)}) "
                     + ("(raw pixels in --quick mode)" if args.quick else "on EfficientNet-Lite0 embeddings")
                     + "; 'GFL ... on X' rows the same fit's X column ('(auto)': the clusters of its t-SNE picture, HDBSCAN "
                       "from 400 points); the oracle knows the style labels.\n")
    for task in sorted({r["task"] for r in training}):
        rows = [r for r in training if r["task"] == task]
        auroc_default = rows[0]["default_auroc"]
        lines.append(f"\n### {task} (default likelihood AUROC on the training set {auroc_default:.3f})\n")
        lines.append("Likelihood AUROC on the training set, per estimator (the default pipeline, on the features named above): "
                     + ", ".join(f"{k} {rows[0][f'auroc_{k}']:.3f}" for k in estimators) + ".\n")
        plain = next(r for r in rows if r["method"] == "plain CE")
        oracle = next(r for r in rows if r["method"] == "oracle style weights")
        gain = oracle["rare"] - plain["rare"]

        def share(r):
            return f"{(r['rare'] - plain['rare']) / gain:.2f}" if gain > 1e-9 else "-"

        lines.append(f"Oracle gain in rare accuracy over plain training: {gain:+.3f}. 'share': the part of it each method wins; "
                     "'common Δ': its common accuracy minus plain's.\n")
        lines.append(markdown_table(["method", "common", "rare", "worst group", "share of the oracle's gain", "common Δ", "n"],
                                    [[r["method"], f"{r['common']:.3f} ± {r['common_std']:.3f}", f"{r['rare']:.3f} ± {r['rare_std']:.3f}",
                                      f"{r['worst']:.3f} ± {r['worst_std']:.3f}", share(r), f"{r['common'] - plain['common']:+.3f}",
                                      r["n"]] for r in rows]))
    name = _results_name(args)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{name}.json").write_text(__import__("json").dumps(payload, indent=1) + "\n")
    (args.out / f"{name}.md").write_text("\n".join(lines))
    if echo:
        print("\n".join(lines))


if __name__ == "__main__":
    main()
