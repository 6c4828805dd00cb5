"""t-SNE settings on real photos: the kernel's degrees of freedom, and landmarks against every point.

The planted-cluster benchmark (tsne_scaling.py) measures cost against N; this checks the
projection defaults on real images embedded by the default model. Data: random crops of the bundled photos
(scikit-image's and scikit-learn's, 19 scenes), with Zipf(1.1) group sizes so that some scenes
are rare; each crop is 25-70% of the photo's shorter side at a random place, flipped at random,
embedded with EfficientNet-Lite0 (the default). Truth: which photo a crop came from. Crops of
one photo can look different (sky against ground), so no method reaches ARI 1; the comparison
between methods on the same embeddings is the point.

Each method runs DatasetEquity.fit on the same embeddings (PCA 50, 3-D t-SNE, `--cluster auto`,
likelihoods) with seeds 0..runs-1 and ``likelihood="cluster"`` (the t-SNE makes
the cluster likelihood: 5,000 landmarks and Barnes-Hut angle 0.5 unless a method says otherwise);
medians are reported.
Run: python benchmarks/tsne_real_photos.py [--n 8000] [--runs 3]   (about 12 minutes on 2 cores with --runs 2)
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import likelihood_errors, machine, markdown_table, write_results  # noqa: E402

SKIMAGE_PHOTOS = ("astronaut", "brick", "camera", "chelsea", "clock", "coffee", "coins", "grass", "gravel",
                  "hubble_deep_field", "immunohistochemistry", "moon", "page", "rocket", "text", "retina")
METHODS = {
    "--likelihood cluster's default (dof 2, 5,000 landmarks)": {},
    "dof 2, 2,500 landmarks": {"tsne_max_samples": 2500},
    "dof 2, every point": {"tsne_max_samples": 0},
    "dof 1, 5,000 landmarks": {"tsne_dof": 1},
    "dof 1, every point": {"tsne_max_samples": 0, "tsne_dof": 1},
    "every point, scikit-learn (the authors'; dof 2)": {"tsne_max_samples": 0, "tsne_backend": "sklearn"},
}
RARE_GROUPS = 5


def photos() -> list[tuple[str, np.ndarray]]:
    import skimage.data
    from sklearn.datasets import load_sample_image

    out = []
    for name in SKIMAGE_PHOTOS:
        image = np.asarray(getattr(skimage.data, name)())
        out.append((name, np.stack([image] * 3, axis=-1) if image.ndim == 2 else image[..., :3]))
    out.append(("motorcycle", np.asarray(skimage.data.stereo_motorcycle()[0])))
    out += [(name, load_sample_image(f"{name}.jpg")) for name in ("china", "flower")]
    return out


def crops_and_embeddings(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """``n`` crops with Zipf group sizes, embedded by the default model; (embeddings, group, names)."""
    from PIL import Image
    from tqdm import tqdm

    from datasetequity.embedding import EfficientNetLite0

    scenes = photos()
    rng = np.random.default_rng(seed)
    share = 1.0 / np.arange(1, len(scenes) + 1) ** 1.1
    groups = rng.choice(len(scenes), size=n, p=share / share.sum())
    backend = EfficientNetLite0(runtime="torch")  # as its results file was measured
    vectors = np.empty((n, backend.dim), dtype=np.float32)
    batch, where = [], []
    for i in tqdm(range(n), desc="crops", unit="img"):
        photo = scenes[groups[i]][1]
        h, w = photo.shape[:2]
        side = int(rng.uniform(0.25, 0.7) * min(h, w))
        top, left = rng.integers(0, h - side + 1), rng.integers(0, w - side + 1)
        crop = Image.fromarray(np.ascontiguousarray(photo[top:top + side, left:left + side]))
        if rng.random() < 0.5:
            crop = crop.transpose(Image.FLIP_LEFT_RIGHT)
        batch.append(backend.preprocess(crop))
        where.append(i)
        if len(batch) == 8 or i == n - 1:  # batch 8: the CPU default
            vectors[where] = backend.embed(np.stack(batch))
            batch, where = [], []
    return vectors, groups, [name for name, _ in scenes]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=8000, help="crops (default 8000)")
    parser.add_argument("--runs", type=int, default=3, help="seeds per method (default 3)")
    args = parser.parse_args()
    from sklearn.metrics import adjusted_rand_score

    from datasetequity import DatasetEquity

    start = time.perf_counter()
    vectors, groups, names = crops_and_embeddings(args.n)
    embed_seconds = time.perf_counter() - start
    sizes = np.bincount(groups, minlength=len(names))
    runs = []
    for seed in range(args.runs):
        for method, settings in METHODS.items():
            start = time.perf_counter()
            # the t-SNE settings compared here make the cluster likelihood: ask for it (the shipped
            # default likelihood never reads the t-SNE, and would use 1,000 picture landmarks)
            model = DatasetEquity(seed=seed, likelihood="cluster", **settings).fit(vectors)
            seconds = time.perf_counter() - start
            cluster_likelihood = model.likelihoods_["cluster"]
            mae, rare_mae, rare = likelihood_errors(cluster_likelihood, groups, RARE_GROUPS)
            runs.append({"method": method, "seed": seed, "seconds": seconds, "ari": float(adjusted_rand_score(groups, model.cluster_id_)),
                         "likelihood_mae": mae, "rare_likelihood_mae": rare_mae,
                         "rare_median_likelihood": float(np.median(cluster_likelihood[rare])),
                         "n_clusters": int(model.n_clusters_), "eps": model.eps_,
                         "landmarks": model.params_.get("tsne_landmarks", 0)})
            print({k: runs[-1][k] for k in ("method", "seed", "seconds", "ari", "rare_likelihood_mae", "n_clusters")}, flush=True)
    rows = []
    for method in METHODS:
        mine = [r for r in runs if r["method"] == method]
        rows.append([method, len(mine)] + [statistics.median(r[k] for r in mine)
                                           for k in ("seconds", "ari", "likelihood_mae", "rare_likelihood_mae", "rare_median_likelihood", "n_clusters")])
    rare_names = ", ".join(f"{names[g]} ({sizes[g]})" for g in np.argsort(sizes)[:RARE_GROUPS])
    md = (
        "# t-SNE settings on real photos\n\n"
        f"`benchmarks/tsne_real_photos.py`: {args.n:,} crops of {len(names)} bundled photos (Zipf group sizes, "
        f"{sizes.max():,} to {sizes.min():,} crops), embedded with EfficientNet-Lite0 in {embed_seconds:.0f} s; "
        "each method is DatasetEquity.fit on the same embeddings with `likelihood=\"cluster\"` and the current defaults otherwise "
        "(embeddings normalised, PCA 50, 3-D t-SNE, `--cluster auto`: HDBSCAN on these sizes), medians over "
        f"{args.runs} seeds, run side by side in one process. ARI: clusters (noise as singletons) against the source photo. "
        f"Rare: the crops of the {RARE_GROUPS} rarest photos ({rare_names}); their planted likelihood is "
        f"{sizes[np.argsort(sizes)[:RARE_GROUPS]].max() / sizes.max():.3f} or less.\n\n"
        + markdown_table(["method", "runs", "seconds", "ARI", "likelihood MAE", "rare MAE", "rare median L", "clusters"], rows)
        + f"\nMachine: {machine()['cpu_count']} cores; versions in tsne_real_photos.json.\n"
    )
    write_results("tsne_real_photos", {"machine": machine(), "settings": vars(args), "group_sizes": dict(zip(names, sizes.tolist())),
                                     "embed_seconds": embed_seconds, "runs": runs}, md)
    print(md)


if __name__ == "__main__":
    main()
