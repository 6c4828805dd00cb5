"""Command line: thin parsing around the pipeline functions, plus printed summaries."""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__
from .weights import DEFAULT_ETA, DEFAULT_GAMMA, TAIL_BELOW

__all__ = ["main"]

# Dataset flags -> the source option each sets (``--version`` is the nuScenes table version).
_SOURCE_FLAGS = (("split", "split"), ("split_file", "split_file"), ("dataset_version", "version"), ("cameras", "cameras"),
                 ("allow_outside_root", "allow_outside_root"), ("annotations", "annotations"), ("images", "images"),
                 ("image_column", "image_column"), ("id_column", "id_column"), ("image_key", "image_key"))


def _auto_or(convert, expected: str):
    """An argparse type: "auto" or ``convert(text)`` (its range is checked with the other options)."""

    def parse(text: str):
        if text == "auto":
            return text
        try:
            return convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected 'auto' or {expected}, got {text!r}") from None

    return parse


_max_samples = _auto_or(int, "an integer >= 0")  # --tsne-max-samples
_theta = _auto_or(float, "a number in (0, 1]")  # --tsne-theta


def _dof(text: str):
    """--tsne-dof: "auto" or a number > 0."""
    if text == "auto":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'auto' or a number > 0, got {text!r}") from None
    if not (np.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected 'auto' or a finite number > 0, got {text!r}")
    return value


def _add_fit_flags(parser: argparse.ArgumentParser) -> None:
    from .clustering import CLUSTER_METHODS, EPS_METHODS, HDBSCAN_BACKENDS
    from .likelihood import LIKELIHOOD_ESTIMATORS, NOISE_POLICIES
    from .neighbors import KNN_BACKENDS
    from .projection import DEFAULT_MAX_SAMPLES, PICTURE_MAX_SAMPLES, PROJECTIONS, TSNE_BACKENDS

    g = parser.add_argument_group("projection and clustering")
    g.add_argument("--projection", choices=PROJECTIONS, default="tsne3d",
                   help="tsne3d: PCA then 3-D t-SNE with PCA init (the paper); tsne2d; pca: 3 principal components; none: raw embeddings (default: %(default)s)")
    g.add_argument("--pca-components", type=int, default=50, help="PCA components before t-SNE, capped by n and dims (default: %(default)s)")
    g.add_argument("--normalize-embeddings", action=argparse.BooleanOptionalAction, default=True,
                   help="divide each embedding by its norm before PCA (cosine geometry); --no-normalize-embeddings keeps "
                        "magnitudes, as the paper did and as raw-pixel features need (docs/method.md#defaults) (default: on)")
    g.add_argument("--perplexity", type=float, default=30.0, help="t-SNE perplexity, capped at (n-1)/3 (default: %(default)s)")
    g.add_argument("--tsne-backend", choices=TSNE_BACKENDS, default="opentsne",
                   help="opentsne: Barnes-Hut; sklearn: reference (default: %(default)s)")
    g.add_argument("--tsne-max-samples", type=_max_samples, default="auto",
                   help="above this many samples t-SNE embeds a seeded random subset of this size, the subset is "
                        "clustered, and every other sample takes the majority label of its 5 nearest subset members "
                        f"(and the median of their coordinates); 0: embed all; auto: {DEFAULT_MAX_SAMPLES} when "
                        f"--likelihood is cluster or combined, else {PICTURE_MAX_SAMPLES} (t-SNE then only draws the "
                        "picture and fills the cluster column) (default: %(default)s)")
    g.add_argument("--tsne-dof", type=_dof, default="auto",
                   help="degrees of freedom of t-SNE's output kernel; auto: scikit-learn's max(1, dims - 1), 2 in 3-D "
                        "(default: %(default)s)")
    g.add_argument("--tsne-theta", type=_theta, default="auto",
                   help="Barnes-Hut opening angle in (0, 1] (opentsne, sklearn): larger is faster and coarser; auto: 0.5 "
                        "when --likelihood is cluster or combined, else 0.8 (t-SNE then only draws the picture) "
                        "(default: %(default)s)")
    g.add_argument("--cluster", choices=CLUSTER_METHODS, default="auto",
                   help="clustering method; auto: HDBSCAN from 400 clustered points, DBSCAN below (the paper: dbscan) "
                        "(default: %(default)s)")
    g.add_argument("--eps", type=float, default=None,
                   help="DBSCAN radius in projected units; omitted: chosen from the k-distance curve and recorded in bank.json")
    g.add_argument("--eps-method", choices=EPS_METHODS, default="quantile",
                   help="how to choose eps when --eps is omitted: a quantile of the k-distances, or their knee (default: %(default)s)")
    g.add_argument("--eps-quantile", type=float, default=0.9, help="k-distance quantile for --eps-method quantile (default: %(default)s)")
    g.add_argument("--min-samples", type=int, default=5, help="DBSCAN/HDBSCAN min_samples, the point itself included (default: %(default)s)")
    g.add_argument("--min-cluster-size", type=int, default=None, help="HDBSCAN min_cluster_size (default: max(2, min-samples))")
    g.add_argument("--hdbscan-backend", choices=HDBSCAN_BACKENDS, default="auto",
                   help="auto: fast_hdbscan when installed (pip install 'datasetequity[hdbscan]'), else scikit-learn (default: %(default)s)")
    g.add_argument("--noise-policy", choices=NOISE_POLICIES, default="singleton",
                   help="singleton: each noise sample is a cluster of one; group: all noise is one cluster (the authors' code); "
                        "nearest: noise joins its nearest cluster (default: %(default)s)")
    g.add_argument("--likelihood", choices=LIKELIHOOD_ESTIMATORS, default="multiscale_groups",
                   help="the estimator in the bank's likelihood column (every one gets a column of its own): cluster, the "
                        "paper's |C_i|/max|C|; density, k-NN distance in the PCA space; multiscale, k-NN distance at "
                        "several data-chosen scales; groups, the size of the sample's mutual-nearest-neighbour group; "
                        "multiscale_groups, the lower of multiscale and groups; combined, the lower of cluster and "
                        "multiscale (docs/method.md) (default: %(default)s)")
    g.add_argument("--density-k", type=int, default=10, help="k of the density likelihood (default: %(default)s)")
    g.add_argument("--knn-backend", choices=KNN_BACKENDS, default="auto",
                   help="nearest neighbours for density, multiscale and groups: auto is faiss when installed (pip install "
                        "'datasetequity[density]'), else scikit-learn (default: %(default)s)")
    g.add_argument("--seed", type=int, default=0, help="seed for every random step (default: %(default)s)")
    g.add_argument("--jobs", dest="n_jobs", type=int, default=None, help="threads for t-SNE (default: all cores)")
    g.add_argument("--max-dbscan-gb", dest="max_dbscan_bytes", type=lambda v: int(float(v) * 1e9), default=None,
                   help="refuse a DBSCAN whose neighbourhoods are estimated above this many GB (default: 8.6, i.e. 8 GiB)")


def _add_preset_flag(parser: argparse.ArgumentParser) -> None:
    from .presets import PRESETS

    # Not --preset: that flag is resnet101's preprocessing preset (EmbedConfig).
    parser.add_argument("--defaults", choices=tuple(PRESETS), default=None,
                        help="a named set of defaults (datasetequity.presets): paper is the paper's --likelihood cluster "
                             "--noise-policy group --no-normalize-embeddings --eta 1 --gamma 5; flags and config keys given explicitly win "
                             "(default: tuned, --likelihood multiscale_groups --normalize-embeddings --eta 0.1 --gamma 2, chosen by the benchmarks: "
                             "docs/method.md#defaults)")


def _add_source_flags(parser: argparse.ArgumentParser) -> None:
    """How SOURCE is read: the same flags for analyze, embed and score (score defaults them to the bank's)."""
    from .sources import available_sources

    g = parser.add_argument_group("input")
    g.add_argument("--dataset", choices=available_sources(), default=None,
                   help="how to read SOURCE (default: folder for a directory, manifest for a .csv/.jsonl file)")
    g.add_argument("--allow-outside-root", action="store_true", default=None,
                   help="manifest, hf: let image paths point outside the manifest's (dataset's) folder")
    g.add_argument("--split", default=None,
                   help="dataset split: kitti train|val|trainval|test; nuscenes train|val|test|mini_train|mini_val|all; "
                        "waymo training|validation|testing; bdd100k train|val|test; hf train|validation|test (and the "
                        "names datasets reads as them: training, valid, val, dev, testing, eval) (default: the training split)")
    g.add_argument("--split-file", default=None, help="kitti: a file of frame ids; nuscenes: a file of scene names (one per line)")
    g.add_argument("--version", dest="dataset_version", default=None, help="nuscenes table version, e.g. v1.0-trainval, v1.0-mini (default: v1.0-trainval)")
    g.add_argument("--cameras", default=None,
                   help="comma-separated cameras: nuscenes CAM_FRONT,CAM_BACK,... (default CAM_FRONT); waymo FRONT,SIDE_LEFT,... (default FRONT)")
    g.add_argument("--annotations", default=None, help="coco: the annotation file (instances_train2017.json)")
    g.add_argument("--images", default=None, help="coco: the folder its file_name entries are relative to (default: SOURCE)")
    g.add_argument("--image-column", default=None, help="hf: the column holding the images (default: image)")
    g.add_argument("--id-column", default=None,
                   help="hf: the column holding the sample ids (default: id when there is one, else the row index, with a warning)")
    g.add_argument("--image-key", default=None,
                   help="webdataset: the member suffix that is each sample's image when samples hold several (left.jpg, "
                        "rgb.png; 'jpg;png' takes the first present) (default: the sample's one image member)")


def _add_embed_flags(parser: argparse.ArgumentParser) -> None:
    from .config import EmbedConfig

    _add_source_flags(parser)
    # One flag per EmbedConfig field, with the field's own help text.
    EmbedConfig.add_arguments(parser.add_argument_group("embedding"))
    parser.add_argument("--weights", dest="weights", default=None, help=argparse.SUPPRESS)  # deprecated: --checkpoint


def _add_report_flags(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("report")
    _add_weight_flags(g, "the highlighted weight curve")
    g.add_argument("--max-points", type=int, default=20_000, help="most points drawn in the scatter; the rarest are always kept (default: %(default)s)")
    g.add_argument("--thumbnails", type=int, default=400, help="most scatter points with a hover thumbnail (default: %(default)s)")


def _report_options(args) -> dict:
    from .report import ReportLimits

    return {"eta": args.eta, "gamma": args.gamma,
            "limits": ReportLimits(max_points=args.max_points, max_hover_thumbnails=args.thumbnails)}


def _local_out(text: str) -> Path:
    """--out: a local folder. Banks and stores are written to local disk only."""
    import re

    if re.match(r"^[A-Za-z][A-Za-z0-9+.-]*://", text):
        raise argparse.ArgumentTypeError(f"{text!r}: --out must be a local folder; the bank and the embedding store are "
                                         "written locally (copy the folder to object storage afterwards)")
    return Path(text)


def _add_common(parser: argparse.ArgumentParser, out_help: str) -> None:
    parser.add_argument("--out", required=True, type=_local_out, help=out_help)
    parser.add_argument("--config", type=Path, default=None,
                        help="TOML file setting any of these flags (keys as the flag names, '-' or '_'); flags given on the command line win")
    parser.add_argument("--quiet", action="store_true", help="no progress bars or summary")


def _add_weight_flags(parser, what: str) -> None:
    """--eta and --gamma of the GFL weight (paper eq. 4), declared once for every command that makes weights."""
    parser.add_argument("--eta", type=float, default=DEFAULT_ETA,
                        help=f"GFL η of {what}: the floor, W >= η/(η+1); 0 gives the focal form (default: %(default)s)")
    parser.add_argument("--gamma", type=float, default=DEFAULT_GAMMA,
                        help=f"GFL γ of {what}: larger weighs common samples down harder (default: %(default)s)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="datasetequity",
        description="Find appearance imbalance in an image dataset and turn it into per-sample loss weights (DatasetEquity).",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("analyze", help="embed, project, cluster and write the likelihood bank",
                       description="Run every stage on SOURCE and write bank.parquet, bank.json, errors.csv and config.toml under --out. "
                                   "Images already embedded under --out are not embedded again.")
    p.add_argument("source", metavar="SOURCE", help="folder of images (searched recursively) or a CSV/JSONL manifest with id,path")
    _add_common(p, "output folder (bank, embedding store, errors, report.html)")
    _add_embed_flags(p)
    _add_fit_flags(p)
    _add_preset_flag(p)
    p.add_argument("--no-report", dest="report", action="store_false", default=True, help="do not write report.html")
    _add_report_flags(p)

    p = sub.add_parser("embed", help="only embed SOURCE into the store under --out",
                       description="Embed every image of SOURCE into the sharded store under --out; a rerun embeds only new or changed images.")
    p.add_argument("source", metavar="SOURCE", help="folder of images or a CSV/JSONL manifest")
    _add_common(p, "output folder holding the embedding store")
    _add_embed_flags(p)
    p.add_argument("--export", type=Path, default=None, help="also write the embeddings as Parquet (sample_id, path, embedding)")

    p = sub.add_parser("cluster", help="project and cluster stored or precomputed embeddings",
                       description="Build a likelihood bank from EMBEDDINGS: a Parquet file with sample_id and embedding columns, "
                                   "an .npy matrix (with --ids), or a folder written by 'embed'.")
    p.add_argument("embeddings", metavar="EMBEDDINGS", type=Path)
    p.add_argument("--ids", type=Path, default=None, help="for .npy: text file with one sample id per line (default: row numbers)")
    _add_common(p, "output folder for the bank")
    _add_fit_flags(p)
    _add_preset_flag(p)

    p = sub.add_parser("weights", help="per-sample Generalized Focal Loss weights from a bank",
                       description="Write sample_id, likelihood, weight with W = (eta + (1 - L)^gamma) / (eta + 1) (paper eq. 4).")
    p.add_argument("bank", metavar="BANK", type=Path, help="bank folder or bank.parquet")
    _add_weight_flags(p, "the weights")
    p.add_argument("--tail-share", type=float, default=None, metavar="S",
                   help="lower η (from --eta, never below 0.01) until the samples with L < 0.5 hold this share of the total weight; "
                        "stronger rare weights at a cost in common accuracy (benchmarks/results/weight_strength.md); prints the η "
                        "to pass to score and export")
    p.add_argument("--out", type=Path, required=True, help="CSV (or .parquet) file to write")
    _add_preset_flag(p)

    from .export import EXPORT_FORMATS

    p = sub.add_parser("export", help="write a bank in the form training code reads (dd3d, bevformer, coco, csv, json, parquet)",
                       description="dd3d: the {id: {cluster_id, cluster_size, largest_cluster_size}} pickle DD3D reads "
                                   "(kitti_training_cluster_info.pkl); bevformer: a copy of an mmdetection3d/BEVFormer info pkl "
                                   "whose infos carry cluster_info; coco: a copy of a COCO annotation file whose images carry the likelihood and weight; csv, json, parquet: the bank table.")
    p.add_argument("bank", metavar="BANK", type=Path, help="bank folder or bank.parquet")
    p.add_argument("--format", dest="fmt", choices=EXPORT_FORMATS, required=True, help="output format")
    p.add_argument("--out", type=Path, required=True, help="file to write")
    p.add_argument("--infos", type=Path, default=None, help="bevformer: the info pkl to annotate (a pickle: needs --trust-pickle)")
    p.add_argument("--trust-pickle", action="store_true", help="allow reading a pickle (pickles can run code when loaded)")
    p.add_argument("--split-file", type=Path, default=None,
                   help="dd3d: the training split's ids (e.g. mv3d_kitti_splits/train.txt), every one of which must be "
                        "in the export (default: the bank's ids and the ids it skipped, from errors.csv beside it)")
    p.add_argument("--fill-missing", choices=("refuse", "common"), default="refuse",
                   help="dd3d, coco: ids of the split (or images of the annotation file) that are not in the bank (skipped "
                        "images): refuse and name them, or give them likelihood 1, the lowest weight, as the authors' code "
                        "does for unknown samples (default: %(default)s)")
    p.add_argument("--annotations", type=Path, default=None,
                   help="coco: the annotation file to copy, each image gaining datasetequity.likelihood and .weight")
    _add_weight_flags(p, "coco: the weight")
    _add_preset_flag(p)

    p = sub.add_parser("import-pkl", help="turn the authors' cluster-info pickle into a bank, for comparison",
                       description="Read {id: {cluster_id, cluster_size, largest_cluster_size}} (the DatasetEquity authors' format) "
                                   "into bank.parquet/bank.json. Needs --trust-pickle: pickles can run code when loaded.")
    p.add_argument("pickle", metavar="PKL", type=Path)
    p.add_argument("--out", type=Path, required=True, help="folder for the bank")
    p.add_argument("--trust-pickle", action="store_true", help="allow reading the pickle")

    p = sub.add_parser("explain", help="attribute shares per likelihood band: what is in the rare clusters?",
                       description="A table of the share of each value of a metadata column (timeofday, weather, location, ...) "
                                   "per likelihood band, rarest first; for numeric columns, the mean per band.")
    p.add_argument("bank", metavar="BANK", type=Path, help="bank folder or bank.parquet")
    p.add_argument("--by", required=True, help="metadata column of the bank")
    p.add_argument("--bands", default="0.1,0.25,0.5", help="band edges in (0, 1), comma-separated (default: %(default)s)")
    p.add_argument("--out", type=Path, default=None, help="also write the table as CSV")

    p = sub.add_parser("score", help="score new images against a bank without refitting",
                       description="Embed SOURCE with the bank's own model and preprocessing, and place each image by its "
                                   "nearest training embeddings in the fitted PCA space: cluster, every likelihood and the "
                                   "weight from a distance-weighted vote of the k nearest, coordinates at the median of their "
                                   "coordinates, and a novel flag for images farther from the training data than the training "
                                   "samples' own nearest neighbours. SOURCE is read as the bank's source was (its --dataset and "
                                   "source flags are the defaults); a flag given here wins, and one that would put the images "
                                   "in another space than the bank's (other cameras) is refused.")
    p.add_argument("bank", metavar="BANK", type=Path, help="run folder written by analyze (it holds the embedding store), or its bank.parquet")
    p.add_argument("source", metavar="SOURCE", help="folder of images, a manifest, or a dataset root (read as the bank's source was)")
    p.add_argument("--out", type=Path, required=True, help="Parquet file for the scores")
    p.add_argument("--k", type=int, default=5, help="training neighbours that vote on the cluster (default: %(default)s)")
    p.add_argument("--novelty-quantile", type=float, default=0.99,
                   help="novel = nearest training distance above this quantile of the training samples' own (default: %(default)s)")
    _add_weight_flags(p, "the weight column")
    _add_preset_flag(p)
    p.add_argument("--model", default=None, help="refuse to run unless this is the bank's model")
    p.add_argument("--batch-size", type=int, default=None, help="images per inference batch (default: 8 on CPU, 64 on CUDA)")
    p.add_argument("--workers", type=int, default=None, help="DataLoader decode workers")
    p.add_argument("--device", default="cpu", help="torch device (default: %(default)s)")
    _add_source_flags(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")

    p = sub.add_parser("quality", help="how well embedding neighbourhoods agree with a metadata column",
                       description="kNN agreement: the mean share of each sample's k nearest neighbours (in embedding space) that "
                                   "share its value of --by, against the share expected by chance. Compare backends with it.")
    p.add_argument("bank", metavar="BANK", type=Path, help="run folder written by analyze, or its bank.parquet")
    p.add_argument("--by", required=True, help="metadata column (timeofday, weather, location, ...)")
    p.add_argument("--k", type=int, default=10, help="neighbours per sample (default: %(default)s)")

    p = sub.add_parser("report", help="write the self-contained HTML report of a bank",
                       description="One HTML file that opens offline: summary, interactive 2-D/3-D scatter, likelihood histogram, "
                                   "cluster sizes, GFL weight curves, galleries of the rarest and largest clusters, attribute "
                                   "breakdowns, skipped inputs. Size bounded by --max-points and --thumbnails.")
    p.add_argument("bank", metavar="BANK", type=Path, help="bank folder or bank.parquet")
    p.add_argument("--out", type=Path, default=None, help="HTML file to write (default: report.html beside the bank)")
    _add_report_flags(p)
    _add_preset_flag(p)

    p = sub.add_parser("figures", help="write static PNG/PDF figures of a bank (matplotlib)",
                       description="projection, likelihood_histogram, cluster_sizes, weight_curves and gallery, as PNG and PDF.")
    p.add_argument("bank", metavar="BANK", type=Path, help="bank folder or bank.parquet")
    p.add_argument("--out", type=Path, required=True, help="folder for the figures")
    _add_weight_flags(p, "the highlighted weight curve")
    _add_preset_flag(p)

    p = sub.add_parser("sample", help="write the bundled demo sample of real photos",
                       description="Write a small folder of real photos (scikit-learn's bundled images) with a planted rare 'night' appearance.")
    p.add_argument("dest", metavar="DIR", type=Path, help="folder to write the photos into")
    p.add_argument("--seed", type=int, default=0, help="seed of the random crops (default: %(default)s)")
    for command in sub.choices.values():
        command.add_argument("-v", "--verbose", action="count", default=0,
                             help="log each stage, the defaults chosen and every skipped input to stderr (-vv: debug)")

    return parser


def _load_config(path: Path, parser: argparse.ArgumentParser) -> dict:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    if not path.is_file():
        raise SystemExit(f"datasetequity: error: config file {str(path)!r} does not exist")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as error:
        raise SystemExit(f"datasetequity: error: {path} is not valid TOML: {error}")
    except UnicodeDecodeError as error:
        raise SystemExit(f"datasetequity: error: {path} is not UTF-8 text (TOML files are): {error}")
    if "datasetequity" in data:
        outside = sorted(k for k in data if k != "datasetequity")
        if outside:
            raise SystemExit(f"datasetequity: error: {path}: settings both at the top level ({', '.join(outside)}) and in a "
                             "[datasetequity] table; put them all in one place")
        data = data["datasetequity"]
    if not isinstance(data, dict):
        raise SystemExit(f"datasetequity: error: {path}: [datasetequity] must be a table of settings")
    actions = {a.dest: a for a in parser._actions if a.dest not in ("help", "config", "out")}
    config = {}
    spelled: dict = {}
    for key, value in data.items():
        dest = key.replace("-", "_")
        if dest in spelled:
            raise SystemExit(f"datasetequity: error: {path}: {spelled[dest]!r} and {key!r} are the same setting; give it once")
        spelled[dest] = key
        if dest not in actions:
            raise SystemExit(f"datasetequity: error: {path}: unknown key {key!r}; expected one of {sorted(actions)}")
        action = actions[dest]
        if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)) and not isinstance(value, bool):
            raise SystemExit(f"datasetequity: error: {path}: {key} must be true or false, got {value!r}")
        if action.choices is not None and value not in action.choices:
            raise SystemExit(f"datasetequity: error: {path}: {key} must be one of {list(action.choices)}, got {value!r}")
        if isinstance(value, (dict, list)):
            raise SystemExit(f"datasetequity: error: {path}: {key} must be a single value, got {value!r}")
        convert = action.type if callable(action.type) and action.type is not str else None
        if convert is not None and isinstance(value, str):
            # argparse would convert a text default itself, and blame the flag: name the file and key.
            try:
                value = convert(value)
            except (ValueError, TypeError, argparse.ArgumentTypeError) as error:
                expected = {int: "an integer", float: "a number"}.get(convert)
                what = f"is not {expected}" if expected else f"is refused: {error}"
                raise SystemExit(f"datasetequity: error: {path}: {key} = {value!r} {what}") from None
        config[dest] = value
    return config


def _subparser(parser, name):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices[name]
    raise KeyError(name)


# Settings that name files: config.toml records them absolute.
_PATH_KEYS = frozenset({"source", "embeddings", "ids", "annotations", "images", "split_file", "checkpoint"})


def _save_config(out: Path, args: argparse.Namespace, config=None) -> None:
    """config.toml: every flag of the run as resolved, the embedding options from ``config``."""
    from dataclasses import asdict

    from ._io import write_text_atomic

    values = dict(vars(args))
    values.pop("weights", None)
    if config is not None:
        values.update(asdict(config))
    from .locations import is_url

    lines = [f"# resolved configuration of this run (datasetequity {__version__})"]
    for key, value in sorted(values.items()):
        if key in ("command", "config", "out", "quiet", "export", "report", "eta", "gamma", "max_points", "thumbnails") or value is None:
            continue
        if key in _PATH_KEYS and not is_url(str(value)):
            value = str(Path(value).resolve())  # the file reused from another folder is still the same file
        if isinstance(value, bool):
            text = "true" if value else "false"
        elif isinstance(value, (int, float)):
            text = repr(value)
        else:
            text = '"' + _printable(value).replace("\\", "\\\\").replace('"', '\\"') + '"'
        lines.append(f"{key} = {text}")
    write_text_atomic(out / "config.toml", "\n".join(lines) + "\n")


def _fit_options(args) -> dict:
    from .pipeline import DatasetEquity

    return {k: getattr(args, k) for k in DatasetEquity().get_params()}


def _embed_config(args):
    """The run's EmbedConfig from the flags (and --config); checked here, before any work."""
    from .config import EmbedConfig

    if getattr(args, "weights", None) is not None:
        print("datasetequity: warning: --weights is now --checkpoint (the loss weights keep the word); "
              "--weights will be removed in the next release", file=sys.stderr)
        if args.checkpoint is None:
            args.checkpoint = args.weights
    return EmbedConfig.from_namespace(args)


def _dataset_options(args, *, needs_dataset: bool = True) -> dict:
    """The source options the flags give; without ``--dataset`` they are refused (``needs_dataset``;
    score takes its dataset from the bank instead)."""
    from .sources import resolve_source  # noqa: F401 - registers the sources

    options = {}
    if args.dataset:
        options["dataset"] = args.dataset
    for flag, key in _SOURCE_FLAGS:
        value = getattr(args, flag, None)
        if value is not None:
            options[key] = value
    given = [f"--{flag.replace('_', '-').replace('dataset-', '')}" for flag, key in _SOURCE_FLAGS
             if getattr(args, flag, None) is not None and key != "allow_outside_root"]
    if given and not args.dataset and needs_dataset:
        raise ValueError(f"{', '.join(given)} needs --dataset")
    return options


def print_summary(bank, timings: dict, *, errors: int = 0, embedded=None, reused=None, out=None, file=None) -> None:
    """The analyze summary: counts, chosen eps, likelihood quantiles, rarest clusters, stage times."""
    file = file or sys.stdout
    table = bank.to_pandas()
    counts = bank.counts()
    params = bank.meta.get("parameters", {})
    say = lambda text="": print(text, file=file)  # noqa: E731
    say(f"samples            {counts['samples']}" + (f"  ({errors} skipped, see errors.csv)" if errors else ""))
    if embedded is not None:
        say(f"embedded           {embedded} new, {reused} reused from the store")
    say(f"clusters           {counts['clusters']}")
    say(f"noise fraction     {counts['noise'] / max(counts['samples'], 1):.1%}  (policy: {params.get('noise_policy')})")
    if params.get("eps") is not None:
        say(f"eps                {params['eps']:.4g}  ({params.get('eps_source')})")
    q = np.quantile(table["likelihood"].to_numpy(), [0.0, 0.05, 0.25, 0.5, 0.75, 1.0])
    say(f"likelihood         {params.get('likelihood', 'cluster')}: "
        + "min {:.3f}  p5 {:.3f}  p25 {:.3f}  median {:.3f}  p75 {:.3f}  max {:.3f}".format(*q))
    rarest = table.nsmallest(3, "likelihood")
    say("rarest samples     " + ", ".join(f"{_printable(r.sample_id)} ({r.likelihood:.3f})" for r in rarest.itertuples()))
    clusters = bank.cluster_table()
    if len(clusters):
        say("rarest clusters    " + ", ".join(f"#{int(r.cluster_id)}: {int(r.size)} (cluster L={r.likelihood:.3f})"
                                            for r in clusters.head(5).itertuples()))
    noise = int(table["is_noise"].sum()) if "is_noise" in table else 0
    if noise:
        say(f"noise samples      {noise}, {params.get('likelihood', 'cluster')} likelihood {table.loc[table['is_noise'], 'likelihood'].min():.3f}"
            f"-{table.loc[table['is_noise'], 'likelihood'].max():.3f}")
    if timings:
        say("time per stage     " + ", ".join(f"{k} {v:.1f}s" for k, v in timings.items()))
    if out is not None:
        say(f"bank               {Path(out) / 'bank.parquet'}")


def _run_analyze(args) -> int:
    from .pipeline import analyze

    config = _embed_config(args)
    result = analyze(args.source, args.out, embed=config, dataset_options=_dataset_options(args), progress=not args.quiet,
                     **_fit_options(args))
    if result.interrupted:  # nothing of the run's outputs is replaced: only the store holds the new work
        print(f"interrupted: {result.embedded} images embedded and kept under {args.out}; run the same command to resume", file=sys.stderr)
        return 130
    _save_config(args.out, args, config)
    if args.report:
        from .report import write_report

        start = time.perf_counter()
        write_report(result.bank, args.out / "report.html", folder=args.out, **_report_options(args))
        result.timings["report"] = time.perf_counter() - start
    if not args.quiet:
        print_summary(result.bank, result.timings, errors=len(result.errors), embedded=result.embedded, reused=result.reused, out=args.out)
    return 0


def _run_embed(args) -> int:
    from .pipeline import embed_source

    config = _embed_config(args)
    samples, embeddings, result = embed_source(args.source, args.out, embed=config, dataset_options=_dataset_options(args),
                                               progress=not args.quiet)
    if result.interrupted:  # a sample list of the images done so far would be taken for the whole source
        print(f"interrupted: {result.embedded} images embedded and kept in {args.out / 'store'}; no sample list or export "
              "written. Run the same command to resume", file=sys.stderr)
        return 130
    _write_sample_list(args.out, samples, result)
    _save_config(args.out, args, config)
    if args.export:
        _export_embeddings(args.export, samples, embeddings)
    if not args.quiet:
        print(f"embedded {result.embedded} new, {result.reused} reused, {len(result.errors)} skipped (errors.csv) "
              f"into {args.out / 'store' / result.model_id}")
    return 0


def _write_sample_list(out: Path, samples, result) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from ._io import atomic_path, write_json_atomic

    table = pa.table({
        "sample_id": [s.sample_id for s in samples],
        "path": [s.relpath for s in samples],
        "fingerprint": pa.array([list(result.image_fingerprints[s.sample_id]) for s in samples], pa.list_(pa.string())),
    })
    with atomic_path(out / "samples.parquet") as tmp:
        pq.write_table(table, tmp)
    write_json_atomic(out / "embedding.json", {"model_id": result.model_id, "model": result.model, "source": result.source})


def _export_embeddings(path: Path, samples, embeddings) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from ._io import atomic_path

    values = pa.array(np.ascontiguousarray(embeddings, dtype=np.float32).ravel())
    table = pa.table({
        "sample_id": [s.sample_id for s in samples],
        "path": [s.relpath for s in samples],
        "embedding": pa.FixedSizeListArray.from_arrays(values, embeddings.shape[1]),
    })
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def _embeddings_from_run(folder: Path):
    import json

    import pyarrow.parquet as pq

    from .store import EmbeddingStore

    info_path, list_path = folder / "embedding.json", folder / "samples.parquet"
    if not (info_path.is_file() and list_path.is_file()):
        raise SystemExit(f"datasetequity: error: {folder} is not an 'embed' output folder: expected {info_path.name} and {list_path.name}")
    info = json.loads(info_path.read_text(encoding="utf-8"))
    table = pq.read_table(list_path).to_pydict()
    model = {"id": info["model_id"], **info["model"]}
    store = EmbeddingStore(folder / "store", model["id"], model["dim"])
    # The fingerprints of each sample's images, as embed stored them (several for multi-camera samples;
    # folders written before the list column joined them with spaces).
    fingerprints = [f.split() if isinstance(f, str) else list(f) for f in table["fingerprint"]]
    embeddings = store.combined(fingerprints, model.get("view_combine", "mean"))
    return table["sample_id"], embeddings, table["path"], {"model": model, "source": info["source"]}, fingerprints


def _run_cluster(args) -> int:
    from .embedding.precomputed import load_precomputed
    from .pipeline import fit_bank

    from .pipeline import DatasetEquity

    estimator = DatasetEquity(**_fit_options(args)).validate()  # checked before any embedding is read
    start = time.perf_counter()
    metadata = None
    if args.embeddings.is_dir():
        ids, embeddings, paths, meta, fingerprints = _embeddings_from_run(args.embeddings)
        import pandas as pd

        metadata = pd.DataFrame({"fingerprint": fingerprints})
    else:
        if args.ids is not None and args.embeddings.suffix.lower() != ".npy":
            raise ValueError(f"--ids applies to .npy matrices only; {args.embeddings} carries its ids in its sample_id column")
        ids, embeddings = load_precomputed(args.embeddings, args.ids)
        if ids is None:
            ids = [str(i) for i in range(len(embeddings))]  # the documented default: row numbers
        paths, meta = None, {"embeddings": {"file": str(args.embeddings)}}
    timings = {"load": time.perf_counter() - start}
    from ._lock import RunLock

    with RunLock(args.out):
        bank = fit_bank(ids, embeddings, args.out, paths=paths, metadata=metadata, meta=meta, timings=timings, estimator=estimator)
    _save_config(args.out, args)
    if not args.quiet:
        print_summary(bank, timings, out=args.out)
    return 0


def _run_weights(args) -> int:

    from .bank import LikelihoodBank

    bank = LikelihoodBank.load(args.bank)
    table = bank.to_pandas()[["sample_id", "likelihood"]]
    chosen = ""
    if args.tail_share is not None:
        args.eta = bank.eta_for_tail_share(args.tail_share, gamma=args.gamma, eta_max=args.eta)
        chosen = f" (chosen for a {args.tail_share:g} tail share; pass --eta {args.eta:.6g} to score and export for the same curve)"
    table["weight"] = bank.weights(table["sample_id"], eta=args.eta, gamma=args.gamma)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    from ._io import atomic_path

    with atomic_path(args.out) as tmp:
        if args.out.suffix.lower() == ".parquet":
            table.to_parquet(tmp, index=False)
        else:
            table.to_csv(tmp, index=False)
    spread = f"; range {table['weight'].min():.4f}-{table['weight'].max():.4f}" if len(table) else "; the bank is empty"
    tail = bank.tail_share(eta=args.eta, gamma=args.gamma)
    below = int((table["likelihood"] < TAIL_BELOW).sum())
    print(f"wrote {len(table)} weights (eta={args.eta:.6g}{chosen}, gamma={args.gamma}{spread}) to {args.out}\n"
          f"{below} samples have L < {TAIL_BELOW:g}; they hold {tail:.1%} of the total weight")
    return 0


def _run_export(args) -> int:
    from .bank import LikelihoodBank, resolve_bank_folder
    from .export import export_bank

    bank = LikelihoodBank.load(args.bank)
    split_ids = None
    if args.fmt == "dd3d":
        split_ids = _split_ids(args.split_file, resolve_bank_folder(args.bank), bank)
    elif args.split_file is not None:
        raise ValueError("--split-file applies to --format dd3d only")
    elif args.fill_missing != "refuse" and args.fmt != "coco":
        raise ValueError("--fill-missing applies to --format dd3d and coco only")
    if args.annotations is not None and args.fmt != "coco":
        raise ValueError("--annotations applies to --format coco only")
    summary = export_bank(bank, args.fmt, args.out, infos=args.infos, trust_pickle=args.trust_pickle, split_ids=split_ids,
                          fill_missing=args.fill_missing, annotations=args.annotations, eta=args.eta, gamma=args.gamma)
    details = ", ".join(f"{k} {v}" for k, v in summary.items() if k not in ("format", "out"))
    print(f"wrote {args.fmt} export to {args.out} ({details})")
    return 0


def _split_ids(split_file, folder: Path, bank) -> list[str]:
    """The ids a dd3d export must cover: the split file's, else the bank's and those it skipped."""
    import csv

    from .sources.base import read_split_file

    if split_file is not None:
        return read_split_file(split_file)
    from .bank import file_digest

    ids = list(bank.sample_ids)
    errors = folder / "errors.csv"
    recorded = (bank.meta.get("files") or {}).get("errors.csv")
    if recorded is not None and (not errors.is_file() or file_digest(errors) != recorded):
        raise ValueError(f"{errors} is not the errors.csv the run that made this bank wrote (missing, or replaced by another "
                         "run): the ids it skipped cannot be known. Run analyze again, or pass --split-file")
    if errors.is_file():
        with open(errors, newline="", encoding="utf-8") as handle:
            ids += [row["sample_id"] for row in csv.DictReader(handle)]
    return ids


def _run_import(args) -> int:
    from .export import import_authors_pickle

    from ._lock import RunLock

    bank = import_authors_pickle(args.pickle, trust_pickle=args.trust_pickle)
    with RunLock(args.out):  # the folder may be a run's, in use by an analyze
        bank.save(args.out)
    counts = bank.counts()
    print(f"imported {counts['samples']} samples in {counts['clusters']} clusters into {args.out / 'bank.parquet'}")
    return 0


def _run_explain(args) -> int:
    import pandas as pd

    from .bank import LikelihoodBank
    from .explain import explain

    try:
        edges = [float(e) for e in args.bands.split(",") if e.strip()]
    except ValueError:
        raise ValueError(f"--bands must be comma-separated numbers, got {args.bands!r}") from None
    table = explain(LikelihoodBank.load(args.bank), args.by, edges)
    with pd.option_context("display.max_columns", 50, "display.width", 160, "display.float_format", "{:.3f}".format):
        print(table.to_string())
    if args.out:
        from ._io import atomic_path

        with atomic_path(args.out) as tmp:
            table.to_csv(tmp)
    return 0


def _run_score(args) -> int:
    from .score import score

    options = _dataset_options(args, needs_dataset=False)
    table = score(args.bank, args.source, args.out, k=args.k, novelty_quantile=args.novelty_quantile, eta=args.eta, gamma=args.gamma,
                  batch_size=args.batch_size, workers=args.workers, device=args.device, progress=not args.quiet,
                  dataset_options=options, model=args.model)
    if not args.quiet:
        q = np.quantile(table["likelihood"], [0.0, 0.5, 1.0])
        print(f"scored {len(table)} images: {int(table['novel'].sum())} novel (nearest training distance > "
              f"{table.attrs['novelty_threshold']:.4g}); likelihood min {q[0]:.3f} median {q[1]:.3f} max {q[2]:.3f}; wrote {args.out}")
    return 0


def _run_quality(args) -> int:
    from .bank import LikelihoodBank
    from .score import bank_embeddings, knn_agreement

    bank = LikelihoodBank.load(args.bank)
    table = bank.to_pandas()
    if args.by not in table:
        raise KeyError(f"the bank has no column {args.by!r}")
    if table[args.by].map(lambda v: isinstance(v, (list, np.ndarray))).any():
        raise ValueError(f"column {args.by!r} holds lists, not one value per sample")
    result = knn_agreement(bank_embeddings(bank, args.bank), table[args.by], k=args.k)
    print(f"{bank.meta.get('model', {}).get('id')}: {args.by} agreement of {result['k']} nearest neighbours "
          f"{result['agreement']:.3f} vs chance {result['chance']:.3f} (lift {result['lift']:.2f}x)")
    return 0


def _run_report(args) -> int:
    from .bank import LikelihoodBank
    from .report import write_report

    from .bank import resolve_bank_folder

    bank = LikelihoodBank.load(args.bank)
    folder = resolve_bank_folder(args.bank)
    out = write_report(bank, args.out or folder / "report.html", folder=folder, **_report_options(args))
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)")
    return 0


def _run_figures(args) -> int:
    from .bank import LikelihoodBank
    from .report import write_figures

    from .bank import resolve_bank_folder

    folder = resolve_bank_folder(args.bank)
    files = write_figures(LikelihoodBank.load(args.bank), args.out, folder=folder, eta=args.eta, gamma=args.gamma)
    print(f"wrote {len(files)} figures to {args.out}")
    return 0


def _run_sample(args) -> int:
    from .sample import make_sample_folder

    dest = make_sample_folder(args.dest, seed=args.seed)
    count = sum(1 for _ in dest.rglob("*.jpg"))
    print(f"wrote {count} photos to {dest} (day/, flower/, and the rare night/)")
    return 0


@contextlib.contextmanager
def _shown_logs(verbose: int, quiet: bool):
    """The library's log on stderr while a command runs: warnings and errors by default, errors
    only with --quiet, stages, chosen defaults and skipped inputs with -v, everything with -vv.
    Taken off again after, so that a caller's later API calls stay silent."""
    import logging

    logger = logging.getLogger("datasetequity")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("datasetequity: %(message)s"))
    previous = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.ERROR if quiet else logging.WARNING if not verbose else logging.INFO if verbose == 1 else logging.DEBUG)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(previous)


def main(argv=None) -> int:
    from ._threads import prefer_passive_omp_wait

    prefer_passive_omp_wait()  # before torch loads: a busy machine must not lose its cores to spinning threads

    parser = build_parser()
    args = parser.parse_args(argv)
    with _shown_logs(args.verbose, getattr(args, "quiet", False)):
        return _run_command(parser, args, argv)


def _run_command(parser, args, argv) -> int:
    from ._lock import RunLockedError
    from .locations import StorageError

    config = _load_config(args.config, _subparser(parser, args.command)) if getattr(args, "config", None) else {}
    preset = args.defaults if getattr(args, "defaults", None) is not None else config.get("defaults")
    if config or preset is not None:
        # A preset changes defaults only: config keys override it, command-line flags override both.
        from .presets import preset_options

        sub = _subparser(parser, args.command)
        dests = {a.dest for a in sub._actions}
        defaults = {k: v for k, v in preset_options(preset).items() if k in dests} if preset is not None else {}
        sub.set_defaults(**{**defaults, **config})
        args = parser.parse_args(argv)
    runner = {
        "analyze": _run_analyze, "embed": _run_embed, "cluster": _run_cluster, "weights": _run_weights,
        "export": _run_export, "import-pkl": _run_import, "explain": _run_explain, "report": _run_report,
        "score": _run_score, "quality": _run_quality,
        "figures": _run_figures, "sample": _run_sample,
    }[args.command]
    try:
        return runner(args)
    except (ValueError, TypeError, FileNotFoundError, NotADirectoryError, KeyError, ImportError, RunLockedError, MemoryError) as error:
        message = error.args[0] if isinstance(error, KeyError) and error.args else error
        print(f"datasetequity: error: {_printable(message)}", file=sys.stderr)
        return 2
    except StorageError as error:
        out = getattr(args, "out", None)
        kept = f"; what was embedded is kept in {_printable(out)}: run the same command again to resume" if out else ""
        print(f"datasetequity: error: {_printable(error)}{kept}", file=sys.stderr)
        return 3
    except OSError as error:
        # An output that cannot be written: --out a file, a read-only folder, a full disk.
        import errno

        where = f"{_printable(error.filename)}: " if error.filename else ""
        hint = ""
        if error.errno in (errno.ENOSPC, errno.EDQUOT):
            hint = "; free some space and run the same command again (what was embedded is kept and reused)"
        elif error.errno in (errno.EACCES, errno.EROFS, errno.EPERM):
            hint = "; write the outputs to a folder you may write to (--out)"
        print(f"datasetequity: error: {where}{error.strerror or error}{hint}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as interrupt:
        out = getattr(args, "out", None)
        if interrupt.args:  # the command said what it kept
            print(f"datasetequity: {_printable(interrupt.args[0])}; run the same command to resume", file=sys.stderr)
            return 130
        if args.command == "score":
            print(f"datasetequity: interrupted; nothing written (the new embeddings are kept in {_printable(args.bank)}'s "
                  "store), run the same command to resume", file=sys.stderr)
            return 130
        kept = f"; what was embedded is kept in {_printable(out)}, run the same command to resume" if out else ""
        print(f"datasetequity: interrupted{kept}", file=sys.stderr)
        return 130


def _printable(value) -> str:
    from .sources.base import printable_name

    return printable_name(str(value))


if __name__ == "__main__":
    sys.exit(main())
