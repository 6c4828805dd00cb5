"""The command line's parser: every command, its flags and their help (``build_parser``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from .. import __version__
from .._validation import flag_name
from ..weights import DEFAULT_ETA, DEFAULT_GAMMA

__all__ = ["SOURCE_FLAGS", "build_parser"]


# Dataset flags -> the source option each sets (``--version`` is the nuScenes table version).
SOURCE_FLAGS = (("split", "split"), ("split_file", "split_file"), ("dataset_version", "version"), ("cameras", "cameras"),
                ("allow_outside_root", "allow_outside_root"), ("annotations", "annotations"), ("images", "images"),
                ("image_column", "image_column"), ("id_column", "id_column"), ("image_key", "image_key"),
                ("unit", "unit"), ("context_margin", "context_margin"), ("min_box_size", "min_box_size"))


def _add_fit_flags(parser: argparse.ArgumentParser) -> None:
    """One flag per fit option, from the option table (fit_options.FIT_OPTIONS)."""
    from ..fit_options import FIT_OPTIONS

    group = parser.add_argument_group("projection and clustering")
    for option in FIT_OPTIONS:
        text = f"{option.flag_help or option.help} (default: {option.described_default()})"
        if isinstance(option.default, bool):
            group.add_argument(option.cli_flag, dest=option.name, action=argparse.BooleanOptionalAction, default=option.default,
                               help=text)
            continue
        group.add_argument(option.cli_flag, dest=option.name, type=option.parse, choices=option.choices, default=option.default,
                           help=text)


def preset_flags(name: str) -> str:
    """A preset's options as the flags that set them (the --defaults help reads the table, so it
    cannot leave one out)."""
    from ..presets import preset_options

    words = []
    for key, value in preset_options(name).items():
        flag = flag_name(key)
        if isinstance(value, bool):
            words.append(flag if value else flag.replace("--", "--no-", 1))
        else:
            words.append(f"{flag} {value:g}" if isinstance(value, float) else f"{flag} {value}")
    return " ".join(words)


def _add_preset_flag(parser: argparse.ArgumentParser) -> None:
    from ..presets import PRESETS

    # Not --preset: that flag is resnet101's preprocessing preset (EmbedConfig).
    parser.add_argument("--defaults", choices=tuple(PRESETS), default=None,
                        help=f"a named set of defaults (datasetequity.presets): paper is the paper's {preset_flags('paper')}; "
                             "flags and config keys given explicitly win (default: tuned, "
                             f"{preset_flags('tuned')}, chosen by the benchmarks: docs/method.md#defaults)".replace("%", "%%"))


def _add_source_flags(parser: argparse.ArgumentParser) -> None:
    """How SOURCE is read: the same flags for analyze, embed and score (score defaults them to the bank's)."""
    from ..sources import available_sources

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
    from ..sources.objects import DEFAULT_CONTEXT_MARGIN, DEFAULT_MIN_BOX_SIZE, UNITS

    g.add_argument("--unit", choices=UNITS, default=None,
                   help="what a sample is: a frame, or each annotated box of bdd100k, coco, kitti, nuscenes and waymo, cropped "
                        "from its frame (ids say where: kitti <frame>:<line>, coco the annotation id, bdd100k <frame>:<label "
                        "id>, nuscenes <annotation>:<camera>, waymo <frame>:<object id>) (default: frame)")
    g.add_argument("--context-margin", type=float, default=None,
                   help=f"--unit object: share of a box's width (height) added on each side before cropping "
                        f"(default: {DEFAULT_CONTEXT_MARGIN:g})")
    g.add_argument("--min-box-size", type=float, default=None,
                   help=f"--unit object: boxes narrower or lower than this many pixels are recorded in errors.csv, not embedded "
                        f"(default: {DEFAULT_MIN_BOX_SIZE:g})")


def _add_embed_flags(parser: argparse.ArgumentParser) -> None:
    from ..embed_config import EmbedConfig

    _add_source_flags(parser)
    # One flag per EmbedConfig field, with the field's own help text.
    EmbedConfig.add_arguments(parser.add_argument_group("embedding"))
    parser.add_argument("--weights", dest="weights", default=None, help=argparse.SUPPRESS)  # deprecated: --checkpoint


def _add_report_flags(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("report")
    _add_weight_flags(g, "the highlighted weight curve")
    g.add_argument("--max-points", type=int, default=20_000, help="most points drawn in the scatter; the rarest are always kept (default: %(default)s)")
    g.add_argument("--thumbnails", type=int, default=400, help="most scatter points with a hover thumbnail (default: %(default)s)")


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


class OptionsParser(argparse.ArgumentParser):
    """An ArgumentParser that keeps the options it is given, by destination (``options``), and its
    commands by name (``commands``): argparse has no public list of either, and ``--config`` files
    and presets are checked against them."""

    def __init__(self, *args, **kwargs):
        self.options: dict[str, argparse.Action] = {}  # before argparse adds --help
        self.commands: dict[str, OptionsParser] = {}
        super().__init__(*args, **kwargs)

    def add_argument(self, *args, **kwargs):
        action = super().add_argument(*args, **kwargs)
        self.options[action.dest] = action
        return action

    def add_argument_group(self, *args, **kwargs):
        group = super().add_argument_group(*args, **kwargs)
        add_to_group = group.add_argument

        def add_argument(*a, **k):
            action = add_to_group(*a, **k)
            self.options[action.dest] = action
            return action

        group.add_argument = add_argument
        return group

    def add_subparsers(self, **kwargs):
        subparsers = super().add_subparsers(parser_class=OptionsParser, **kwargs)
        add_parser = subparsers.add_parser

        def add_command(name, **k):
            self.commands[name] = add_parser(name, **k)
            return self.commands[name]

        subparsers.add_parser = add_command
        return subparsers


def build_parser() -> OptionsParser:
    parser = OptionsParser(
        prog="datasetequity",
        description="Find appearance imbalance in an image dataset and turn it into per-sample loss weights (DatasetEquity).",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    _add_bank_commands(sub)
    _add_export_commands(sub)
    _add_scoring_commands(sub)
    _add_view_commands(sub)
    for command in parser.commands.values():
        command.add_argument("-v", "--verbose", action="count", default=0,
                             help="log each stage, the defaults chosen and every skipped input to stderr (-vv: debug)")

    return parser


def _add_bank_commands(sub) -> None:
    """analyze, embed, cluster and weights: the commands that make a bank or its weights."""
    p = sub.add_parser("analyze", help="embed, project, cluster and write the likelihood bank",
                       description="Run every stage on SOURCE and write bank.parquet, bank.json, errors.csv and config.toml under --out. "
                                   "Images already embedded under --out are not embedded again.")
    p.add_argument("source", metavar="SOURCE", help="folder of images (searched recursively) or a CSV/JSONL manifest with id,path")
    _add_common(p, "output folder (bank, embedding store, errors, report.html)")
    _add_embed_flags(p)
    _add_fit_flags(p)
    _add_preset_flag(p)
    p.add_argument("--no-report", dest="report", action="store_false", default=True,
                   help="do not write report.html; with --clusters auto and a likelihood not made from the clusters, the "
                   "t-SNE and the clustering are skipped too")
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


def _add_export_commands(sub) -> None:
    """export, import-pkl and explain: a bank in the forms training code reads, and what it holds."""
    from ..export import EXPORT_FORMATS

    p = sub.add_parser("export", help="write a bank in the form training code reads (dd3d, bevformer, coco, csv, json, parquet)",
                       description="dd3d: the {id: {cluster_id, cluster_size, largest_cluster_size}} pickle DD3D reads "
                                   "(kitti_training_cluster_info.pkl); bevformer: a copy of an mmdetection3d/BEVFormer info pkl "
                                   "whose infos carry cluster_info; coco: a copy of a COCO annotation file whose images carry the likelihood and weight; csv, json, parquet: the bank table with each sample's GFL weight.")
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
    _add_weight_flags(p, "coco, csv, json, parquet: the weight")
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


def _add_scoring_commands(sub) -> None:
    """score and quality: new images against a bank, and how well its neighbourhoods follow metadata."""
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
    from ..embed_config import RUN_FIELDS, EmbedConfig

    # Only the embedding options that leave an embedding unchanged: the rest are the bank's own.
    EmbedConfig.add_arguments(p.add_argument_group("embedding"), only=RUN_FIELDS)
    _add_source_flags(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")

    p = sub.add_parser("quality", help="how well embedding neighbourhoods agree with a metadata column",
                       description="kNN agreement: the mean share of each sample's k nearest neighbours (in embedding space) that "
                                   "share its value of --by, against the share expected by chance. Compare backends with it.")
    p.add_argument("bank", metavar="BANK", type=Path, help="run folder written by analyze, or its bank.parquet")
    p.add_argument("--by", required=True, help="metadata column (timeofday, weather, location, ...)")
    p.add_argument("--k", type=int, default=10, help="neighbours per sample (default: %(default)s)")


def _add_view_commands(sub) -> None:
    """report, figures and sample: what a user looks at, and the demo photos."""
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
