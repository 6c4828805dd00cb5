"""The command line's parser: every command, its flags and their help (``build_parser``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from .. import __version__
from .._validation import flag_name
from ..options import Option
from ..sources.source_options import SOURCE_FLAGS, SOURCE_OPTIONS
from ..weights import TAIL_SHARE_OPTION, WEIGHT_OPTIONS

__all__ = ["COMMAND_OPTIONS", "SOURCE_FLAGS", "build_parser"]


def _local_out(text: str) -> Path:
    """--out: a local folder. Banks and stores are written to local disk only."""
    import re

    if re.match(r"^[A-Za-z][A-Za-z0-9+.-]*://", text):
        raise argparse.ArgumentTypeError(f"{text!r}: --out must be a local folder; the bank and the embedding store are "
                                         "written locally (copy the folder to object storage afterwards)")
    return Path(text)


# The commands' own options (the others are the tables of fit, embedding, source, weight, report,
# export and score options); several commands take one, its {what} filled per command.
COMMAND_OPTIONS = {option.name: option for option in (
    Option("out", None, "path", "{what}", parse=Path, required=True),
    Option("config", None, "path", "TOML file setting any of these flags (keys as the flag names, '-' or '_'); flags given on "
           "the command line win", parse=Path),
    Option("quiet", False, "bool", "no progress bars or summary", switch="on"),
    Option("verbose", 0, "int", "log each stage, the defaults chosen and every skipped input to stderr (-vv: debug)",
           switch="count", short="-v", default_text="warnings only"),
    Option("report", True, "bool", "do not write report.html; with --clusters auto and a likelihood not made from the clusters, "
           "the t-SNE and the clustering are skipped too", switch="off", default_text="write it"),
    Option("export", None, "path", "also write the embeddings as Parquet (sample_id, path, embedding)", parse=Path),
    Option("ids", None, "path", "for .npy: text file with one sample id per line", parse=Path, default_text="row numbers"),
    Option("by", None, "str", "metadata column {what}", required=True),
    Option("gallery", None, "path", "also write an HTML page of the picks (thumbnails, reasons, nearest training image)",
           parse=Path, default_text="none"),
    Option("bands", "0.1,0.25,0.5", "str", "band edges in (0, 1), comma-separated"),
    Option("seed", 0, "int", "seed of the random crops", parse=int),
    Option("weights", None, "str", "deprecated: --checkpoint", flag="--weights"),
)}
_QUALITY_K = Option("k", 10, "int", "neighbours per sample", parse=int)
_LOCAL_OUT = Option("out", None, "path", "{what}", parse=_local_out, required=True)
_OPTIONAL_OUT = Option("out", None, "path", "{what}", parse=Path, default_text="{default}")


def _add(parser, options, **kwargs) -> None:
    for option in options:
        option.add_to(parser, **kwargs)


def _add_fit_flags(parser: argparse.ArgumentParser) -> None:
    """One flag per fit option, from the option table (fit_options.FIT_OPTIONS)."""
    from ..fit_options import FIT_OPTIONS

    _add(parser.add_argument_group("projection and clustering"), FIT_OPTIONS)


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


def defaults_option() -> Option:
    """--defaults: a named set of defaults (its help says what each sets, read from the table)."""
    from ..presets import PRESETS

    # Not --preset: that flag is resnet101's preprocessing preset (EmbedConfig).
    return Option("defaults", None, "str", f"a named set of defaults (datasetequity.presets): paper is the paper's "
                  f"{preset_flags('paper')}; flags and config keys given explicitly win", choices=tuple(PRESETS),
                  default_text=f"tuned, {preset_flags('tuned')}, chosen by the benchmarks: docs/method.md#defaults")


def _add_preset_flag(parser: argparse.ArgumentParser) -> None:
    defaults_option().add_to(parser, unset=True)


def _add_source_flags(parser: argparse.ArgumentParser) -> None:
    """How SOURCE is read: the same flags for analyze, embed and score (score defaults them to the bank's)."""
    _add(parser.add_argument_group("input"), SOURCE_OPTIONS, unset=True)


def _add_embed_flags(parser: argparse.ArgumentParser) -> None:
    from ..embed_config import EmbedConfig

    _add_source_flags(parser)
    # One flag per EmbedConfig field, with the field's own help text.
    EmbedConfig.add_arguments(parser.add_argument_group("embedding"))
    action = COMMAND_OPTIONS["weights"].add_to(parser)
    action.help = argparse.SUPPRESS  # deprecated: --checkpoint


def _add_report_flags(parser: argparse.ArgumentParser) -> None:
    from ..report import REPORT_OPTIONS

    g = parser.add_argument_group("report")
    _add_weight_flags(g, "the highlighted weight curve")
    _add(g, REPORT_OPTIONS)


def _add_common(parser: argparse.ArgumentParser, out_help: str) -> None:
    _LOCAL_OUT.add_to(parser, what=out_help)
    _add(parser, (COMMAND_OPTIONS["config"], COMMAND_OPTIONS["quiet"]))


def _out(parser, what: str, optional_default: str | None = None) -> None:
    """--out of a command that writes one file or folder (``optional_default``: where it goes when not given)."""
    if optional_default is None:
        COMMAND_OPTIONS["out"].add_to(parser, what=what)
    else:
        _OPTIONAL_OUT.add_to(parser, what=what, default=optional_default)


def _add_weight_flags(parser, what: str) -> None:
    """--eta and --gamma of the GFL weight (paper eq. 4), declared once for every command that makes weights."""
    _add(parser, WEIGHT_OPTIONS, what=what)


class OptionsParser(argparse.ArgumentParser):
    """An ArgumentParser that keeps the options it is given, by destination (``options``), and its
    commands by name (``commands``): argparse has no public list of either, and ``--config`` files
    and presets are checked against them."""

    def __init__(self, *args, **kwargs):
        self.options: dict[str, argparse.Action] = {}  # before argparse adds --help
        self.declared: dict[str, Option] = {}  # the option behind each flag (Option.add_to records it)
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
        group.declared = self.declared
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
    _add_evaluation_command(sub)
    _add_selection_command(sub)
    _add_view_commands(sub)
    for command in parser.commands.values():
        COMMAND_OPTIONS["verbose"].add_to(command)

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
    COMMAND_OPTIONS["report"].add_to(p)
    _add_report_flags(p)

    p = sub.add_parser("embed", help="only embed SOURCE into the store under --out",
                       description="Embed every image of SOURCE into the sharded store under --out; a rerun embeds only new or changed images.")
    p.add_argument("source", metavar="SOURCE", help="folder of images or a CSV/JSONL manifest")
    _add_common(p, "output folder holding the embedding store")
    _add_embed_flags(p)
    COMMAND_OPTIONS["export"].add_to(p)

    p = sub.add_parser("cluster", help="project and cluster stored or precomputed embeddings",
                       description="Build a likelihood bank from EMBEDDINGS: a Parquet file with sample_id and embedding columns, "
                                   "an .npy matrix (with --ids), or a folder written by 'embed'.")
    p.add_argument("embeddings", metavar="EMBEDDINGS", type=Path)
    COMMAND_OPTIONS["ids"].add_to(p)
    _add_common(p, "output folder for the bank")
    _add_fit_flags(p)
    _add_preset_flag(p)

    p = sub.add_parser("weights", help="per-sample Generalized Focal Loss weights from a bank",
                       description="Write sample_id, likelihood, weight with W = (eta + (1 - L)^gamma) / (eta + 1) (paper eq. 4).")
    p.add_argument("bank", metavar="BANK", type=Path, help="bank folder or bank.parquet")
    _add_weight_flags(p, "the weights")
    TAIL_SHARE_OPTION.add_to(p)
    _out(p, "CSV (or .parquet) file to write")
    _add_preset_flag(p)


def _add_export_commands(sub) -> None:
    """export, import-pkl and explain: a bank in the forms training code reads, and what it holds."""
    from ..export import EXPORT_FLAG_OPTIONS

    p = sub.add_parser("export", help="write a bank in the form training code reads (dd3d, bevformer, coco, csv, json, parquet)",
                       description="dd3d: the {id: {cluster_id, cluster_size, largest_cluster_size}} pickle DD3D reads "
                                   "(kitti_training_cluster_info.pkl); bevformer: a copy of an mmdetection3d/BEVFormer info pkl "
                                   "whose infos carry cluster_info; coco: a copy of a COCO annotation file whose images carry the likelihood and weight; csv, json, parquet: the bank table with each sample's GFL weight.")
    p.add_argument("bank", metavar="BANK", type=Path, help="bank folder or bank.parquet")
    _add(p, EXPORT_FLAG_OPTIONS[:1])
    _out(p, "file to write")
    _add(p, EXPORT_FLAG_OPTIONS[1:])
    _add_weight_flags(p, "coco, csv, json, parquet: the weight")
    _add_preset_flag(p)

    p = sub.add_parser("import-pkl", help="turn the authors' cluster-info pickle into a bank, for comparison",
                       description="Read {id: {cluster_id, cluster_size, largest_cluster_size}} (the DatasetEquity authors' format) "
                                   "into bank.parquet/bank.json. Needs --trust-pickle: pickles can run code when loaded.")
    p.add_argument("pickle", metavar="PKL", type=Path)
    _out(p, "folder for the bank")
    EXPORT_FLAG_OPTIONS[2].add_to(p)

    p = sub.add_parser("explain", help="attribute shares per likelihood band: what is in the rare clusters?",
                       description="A table of the share of each value of a metadata column (timeofday, weather, location, ...) "
                                   "per likelihood band, rarest first; for numeric columns, the mean per band.")
    p.add_argument("bank", metavar="BANK", type=Path, help="bank folder or bank.parquet")
    COMMAND_OPTIONS["by"].add_to(p, what="of the bank")
    COMMAND_OPTIONS["bands"].add_to(p)
    _out(p, "also write the table as CSV", optional_default="no file")


def _add_new_image_flags(parser) -> None:
    """How score and select embed and read new images: only the embedding options that leave an
    embedding unchanged (the rest are the bank's own), and the source flags (defaulting to the bank's)."""
    from ..embed_config import RUN_FIELDS, EmbedConfig

    EmbedConfig.add_arguments(parser.add_argument_group("embedding"), only=RUN_FIELDS)
    _add_source_flags(parser)
    COMMAND_OPTIONS["quiet"].add_to(parser)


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
    from ..score import SCORE_OPTIONS

    _out(p, "Parquet file for the scores")
    _add(p, SCORE_OPTIONS[:2])
    _add_weight_flags(p, "the weight column")
    _add_preset_flag(p)
    SCORE_OPTIONS[2].add_to(p)
    _add_new_image_flags(p)

    p = sub.add_parser("quality", help="how well embedding neighbourhoods agree with a metadata column",
                       description="kNN agreement: the mean share of each sample's k nearest neighbours (in embedding space) that "
                                   "share its value of --by, against the share expected by chance. Compare backends with it.")
    p.add_argument("bank", metavar="BANK", type=Path, help="run folder written by analyze, or its bank.parquet")
    COMMAND_OPTIONS["by"].add_to(p, what="(timeofday, weather, location, ...)")
    _QUALITY_K.add_to(p)


def _add_evaluation_command(sub) -> None:
    """evaluate: a model's metric by appearance rarity."""
    from ..evaluation import EVALUATE_OPTIONS

    p = sub.add_parser("evaluate", help="a model's metric per likelihood slice: the rare tail, rarity bins, classes",
                       description="Join a model's per-sample results (correct, loss or score per sample id) to the likelihoods "
                                   "of LIKELIHOODS (a run folder, its bank.parquet, or the table 'score' writes for new images) "
                                   "and give the metric over all samples, the tail (L < 0.5) against the rest, each rarity bin "
                                   "and each class, with 95% bootstrap intervals; --compare puts a second run (trained with the "
                                   "weights) beside it, with the paired difference.")
    p.add_argument("likelihoods", metavar="LIKELIHOODS", type=Path, help="run folder, bank.parquet, or a score table (.parquet/.csv)")
    _add(p, EVALUATE_OPTIONS)
    _out(p, "the table to write (.csv, or .json for records)")


def _add_selection_command(sub) -> None:
    """select: pool images to label next."""
    from ..score import SCORE_OPTIONS
    from ..selection import SELECT_OPTIONS

    p = sub.add_parser("select", help="pick pool images to label next: rare in the bank, novel, not near-duplicates",
                       description="Embed POOL with the bank's own model and place it in the bank (as score does, no refit), "
                                   "then pick --budget images greedily: each candidate counts for its rarity (1 - L) or its "
                                   "novelty, times its distance to the nearest earlier pick over --radius (capped at 1), so "
                                   "the picks fill the rare regions without repeating one scene. Writes the picks in order "
                                   "with the reason for each (a CSV or JSON manifest of ids and paths for a labelling tool) "
                                   "and, with --gallery, an HTML page of them beside their nearest training image.")
    p.add_argument("bank", metavar="BANK", type=Path, help="run folder written by analyze (it holds the embedding store), or its bank.parquet")
    p.add_argument("pool", metavar="POOL", help="folder of unlabeled images, a manifest, or a dataset root (read as the bank's source was)")
    _add(p, SELECT_OPTIONS)
    _add(p, SCORE_OPTIONS[:2])
    _out(p, "the manifest of picks to write (.csv, or .json for records)")
    COMMAND_OPTIONS["gallery"].add_to(p)
    _add_new_image_flags(p)


def _add_view_commands(sub) -> None:
    """report, figures and sample: what a user looks at, and the demo photos."""
    p = sub.add_parser("report", help="write the self-contained HTML report of a bank",
                       description="One HTML file that opens offline: summary, interactive 2-D/3-D scatter, likelihood histogram, "
                                   "cluster sizes, GFL weight curves, galleries of the rarest and largest clusters, attribute "
                                   "breakdowns, skipped inputs. Size bounded by --max-points and --thumbnails.")
    p.add_argument("bank", metavar="BANK", type=Path, help="bank folder or bank.parquet")
    _out(p, "HTML file to write", optional_default="report.html beside the bank")
    _add_report_flags(p)
    _add_preset_flag(p)

    p = sub.add_parser("figures", help="write static PNG/PDF figures of a bank (matplotlib)",
                       description="projection, likelihood_histogram, cluster_sizes, weight_curves and gallery, as PNG and PDF.")
    p.add_argument("bank", metavar="BANK", type=Path, help="bank folder or bank.parquet")
    _out(p, "folder for the figures")
    _add_weight_flags(p, "the highlighted weight curve")
    _add_preset_flag(p)

    p = sub.add_parser("sample", help="write the bundled demo sample of real photos",
                       description="Write a small folder of real photos (scikit-learn's bundled images) with a planted rare 'night' appearance.")
    p.add_argument("dest", metavar="DIR", type=Path, help="folder to write the photos into")
    COMMAND_OPTIONS["seed"].add_to(p)
