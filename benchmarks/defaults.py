"""Which automatic eps, clustering and noise policy should be the default?

Planted data with a known answer: Gaussian clusters with heavy-tailed sizes in 128-d
(the regime MEASURED.md warned about), projected with our default PCA + 3-D t-SNE. For
each clustering setting we report
- ARI of the clustering against the planted clusters (noise points as one label);
- AUROC of (1 - likelihood) for finding samples of rare planted clusters (< 10% of the largest);
- Spearman correlation between our likelihood and the planted one (|C_true| / max).
Medians over seeds. Run: python benchmarks/defaults.py [--quick]
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr
from sklearn.metrics import adjusted_rand_score, roc_auc_score

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, markdown_table, write_results  # noqa: E402

from datasetequity import cluster_likelihood, cluster_points, project  # noqa: E402


def planted(seed: int, n_clusters: int, spread: float, n_features: int = 128):
    rng = np.random.default_rng(seed)
    # Zipf-like sizes: a few big clusters and a long tail of small ones.
    sizes = np.maximum(8, (1200 / np.arange(1, n_clusters + 1) ** 1.1).astype(int))
    # Centre distance ~ spread * sqrt(2 * d) against a within-cluster radius ~ sqrt(d).
    centres = rng.normal(0, 1, size=(n_clusters, n_features)) * spread
    X = np.vstack([c + rng.normal(0, 1.0, size=(s, n_features)) for c, s in zip(centres, sizes)])
    y = np.repeat(np.arange(n_clusters), sizes)
    return X, y, sizes


SETTINGS = [
    ("dbscan", {"eps_method": "knee"}),
    ("dbscan", {"eps_method": "quantile", "eps_quantile": 0.25}),
    ("dbscan", {"eps_method": "quantile", "eps_quantile": 0.5}),
    ("dbscan", {"eps_method": "quantile", "eps_quantile": 0.75}),
    ("dbscan", {"eps_method": "quantile", "eps_quantile": 0.9}),
    ("hdbscan", {}),
    ("hdbscan", {"min_cluster_size": 10}),
]
POLICIES = ("singleton", "group", "nearest")
SPREADS = (0.6, 0.3)  # well separated, and touching


def label(method, options):
    if method == "hdbscan":
        return f"hdbscan mcs={options.get('min_cluster_size', 5)}"
    if options["eps_method"] == "knee":
        return "dbscan eps=knee"
    return f"dbscan eps=q{options['eps_quantile']:.2f}"


def real_photos(seeds) -> list[dict]:
    import tempfile

    from datasetequity import embed_source
    from datasetequity.demo import make_sample_folder

    with tempfile.TemporaryDirectory() as tmp:
        folder = make_sample_folder(Path(tmp) / "sample")
        samples, embeddings, _ = embed_source(folder, Path(tmp) / "run", progress=False)
    group = np.array([s.sample_id.split("/")[0] for s in samples])
    night, y = group == "night", np.unique(group, return_inverse=True)[1]
    rows: dict[tuple, list] = {}
    for seed in seeds:
        points = project(embeddings, "tsne3d", seed=seed, normalize=False).points
        for method, options in SETTINGS:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                clustering = cluster_points(points, method=method, min_samples=5, **options)
                for policy in POLICIES:
                    likelihood = cluster_likelihood(clustering.labels, policy, points).likelihood
                    rows.setdefault((label(method, options), policy), []).append(
                        {
                            "ari": adjusted_rand_score(y, clustering.labels),
                            "auroc_night": roc_auc_score(night, 1 - likelihood),
                            "mean_l_night": float(likelihood[night].mean()),
                            "noise": clustering.noise_fraction,
                        }
                    )
    return [
        {"clustering": k[0], "noise_policy": k[1], **{m: float(np.median([r[m] for r in v])) for m in v[0]}}
        for k, v in rows.items()
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 seeds, 10 clusters")
    parser.add_argument("--seeds", type=int, default=3)
    args = parser.parse_args()
    seeds = range(2 if args.quick else args.seeds)
    n_clusters = 10 if args.quick else 20
    rows: dict[tuple, list] = {}
    timings = []
    for seed, spread in [(s, sp) for sp in SPREADS for s in seeds]:
        X, y, sizes = planted(seed, n_clusters, spread)
        true_l = sizes[y] / sizes.max()
        rare = sizes[y] < 0.1 * sizes.max()
        start = time.perf_counter()
        points = project(X, "tsne3d", seed=seed, normalize=False).points
        timings.append(time.perf_counter() - start)
        for method, options in SETTINGS:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                clustering = cluster_points(points, method=method, min_samples=5, **options)
            for policy in POLICIES:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    result = cluster_likelihood(clustering.labels, policy, points)
                key = (spread, label(method, options), policy)
                rows.setdefault(key, []).append(
                    {
                        "ari": adjusted_rand_score(y, clustering.labels),
                        "auroc_rare": roc_auc_score(rare, 1 - result.likelihood),
                        "spearman": spearmanr(result.likelihood, true_l).statistic,
                        "noise": clustering.noise_fraction,
                        "clusters": clustering.n_clusters,
                    }
                )
    photo_rows = real_photos(seeds)
    summary = []
    for (spread, setting, policy), runs in rows.items():
        med = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
        summary.append({"spread": spread, "clustering": setting, "noise_policy": policy, **med, "runs": runs})
    payload = {
        "machine": machine(),
        "data": {"n_planted_clusters": n_clusters, "n_features": 128, "seeds": list(seeds), "rare": "< 10% of largest", "spreads": list(SPREADS)},
        "tsne_seconds_median": float(np.median(timings)),
        "results": summary,
        "real_photos": photo_rows,
    }
    header = ["centre spread", "clustering", "noise policy", "ARI", "AUROC rare", "Spearman L", "noise", "clusters"]
    table = markdown_table(header, [[r["spread"], r["clustering"], r["noise_policy"], r["ari"], r["auroc_rare"], r["spearman"], r["noise"], r["clusters"]] for r in summary])
    md = (
        "# Default clustering settings on planted data\n\n"
        f"{n_clusters} Gaussian clusters (128-d, Zipf sizes, N={len(y)}), PCA + 3-D t-SNE (openTSNE), min_samples=5. "
        f"Medians over {len(list(seeds))} seeds. ARI counts noise as one label; AUROC of 1 - L for samples of clusters "
        "under 10% of the largest; Spearman between our L and the planted |C|/max|C|.\n\n"
        f"Command: `{payload['machine']['command']}` on {payload['machine']['date']}, "
        f"{payload['machine']['cpu_count']} cores.\n\n" + table
        + "\n## Real photos: the bundled sample\n\n"
        "`datasetequity sample` (30 day temple crops, 12 flower crops, 3 night-darkened temple crops), "
        "EfficientNet-Lite0 embeddings, PCA + 3-D t-SNE. The 3 night photos are fewer than min_samples=5, so no "
        "clustering can make them a cluster: whether they come out rare depends on the noise policy. "
        "AUROC of 1 - L for the night photos and their mean L, medians over seeds.\n\n"
        + markdown_table(["clustering", "noise policy", "ARI (3 groups)", "AUROC night", "mean L night", "noise"],
                         [[r["clustering"], r["noise_policy"], r["ari"], r["auroc_night"], r["mean_l_night"], r["noise"]] for r in photo_rows])
    )
    json_path, md_path = write_results("defaults" + ("-quick" if args.quick else ""), payload, md)
    print(md)
    print(f"wrote {json_path} and {md_path}")


if __name__ == "__main__":
    main()
