"""Scoring new images against an existing bank, without refitting.

``score`` rebuilds the embedding model from the bank's full record (model, checkpoint,
runtime, preprocessing: :meth:`EmbedConfig.from_record`), refuses when that does not give
the bank's model id, embeds the new images, and hands them to the fitted estimator's
:meth:`DatasetEquity.place` (loaded from ``fitted.npz``): cluster and likelihood from a
distance-weighted vote of the nearest training samples in the fitted PCA space, and a
*novel* flag when the nearest training sample is farther than ``novelty_quantile`` of the
training samples' own nearest-neighbour distances.
"""

from __future__ import annotations

import errno
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from ._validation import check_positive_int, flag_name
from .bank import LikelihoodBank, resolve_bank_folder
from .options import Option
from .weights import DEFAULT_ETA, DEFAULT_GAMMA, generalized_focal_weight

__all__ = ["SCORE_OPTIONS", "bank_embeddings", "check_k", "place_source", "score", "source_options_for_scoring"]


def _check_quantile(value) -> None:
    if not (isinstance(value, (int, float)) and not isinstance(value, bool) and 0 < value <= 1):
        raise ValueError(f"novelty_quantile must be in (0, 1], got {value!r}")


# score's own options (beside the weight's, the embedding options that leave an embedding
# unchanged, and the source's, which default to the bank's).
SCORE_OPTIONS = (
    Option("k", 5, "int", "training neighbours that vote on the cluster", parse=int, check=lambda value: check_k(value)),
    Option("novelty_quantile", 0.99, "float", "novel = nearest training distance above this quantile of the training samples' own",
           parse=float, check=_check_quantile),
    Option("model", None, "str", "refuse to run unless this is the bank's model", default_text="the bank's, whatever it is"),
)


def bank_embeddings(bank: LikelihoodBank, folder) -> np.ndarray:
    """The training embeddings behind a bank made by ``analyze``, from its store, in bank order."""
    from .store import EmbeddingStore

    table = bank.to_pandas()
    if "fingerprint" not in table:
        raise ValueError("this bank has no 'fingerprint' column (it was not made by analyze), so its embeddings cannot be found")
    model = bank.meta.get("model") or {}
    if not model.get("id"):
        raise ValueError("this bank records no embedding model (it was not made by analyze), so its embeddings cannot be found")
    store = EmbeddingStore(resolve_bank_folder(folder) / "store", model["id"], model["dim"])
    return store.combined([list(f) for f in table["fingerprint"]], model.get("view_combine", "mean"))


def score(bank_folder, source, out=None, *, k: int = 5, novelty_quantile: float = 0.99, eta: float = DEFAULT_ETA, gamma: float = DEFAULT_GAMMA,
          batch_size: int | str = "auto", workers: int | str = "auto", device: str = "cpu", progress: bool = True, dataset_options: dict | None = None,
          model: str | None = None, max_pixels: int | None = None, shard_size: int = 1024) -> pd.DataFrame:
    """Embed ``source`` with the bank's own model and place every image in the bank.

    ``bank_folder`` is the run folder or its ``bank.parquet``. The new images' embeddings
    go into the bank folder's store (so scoring again is cheap); images that cannot be used
    are listed in ``score_errors.csv`` there; when the bank's folder cannot be written (a
    shared, read-only bank) they go to ``<out stem>.score/`` beside ``out`` instead, with a
    warning. ``model``, if given, must be the bank's model:
    a mismatch is refused. ``device``, ``batch_size``, ``workers``, ``max_pixels`` and
    ``shard_size`` are :class:`~datasetequity.embed_config.EmbedConfig`'s, the options that
    leave an embedding unchanged. Returns the table also written to ``out`` (Parquet) when
    given, with ``path`` and ``weight`` added.
    """
    from .weights import check_gfl_parameters

    check_gfl_parameters(eta, gamma)
    table, *_ = place_source(bank_folder, source, out, k=k, novelty_quantile=novelty_quantile, batch_size=batch_size, workers=workers,
                               device=device, progress=progress, dataset_options=dataset_options, model=model, max_pixels=max_pixels,
                               shard_size=shard_size)
    table["weight"] = generalized_focal_weight(table["likelihood"].to_numpy(), eta=eta, gamma=gamma)
    if out is not None:
        from ._io import atomic_path

        with atomic_path(out) as tmp:
            table.to_parquet(tmp, index=False)
    return table


def place_source(bank_folder, source, out=None, *, k: int = 5, novelty_quantile: float = 0.99, batch_size: int | str = "auto",
                 workers: int | str = "auto", device: str = "cpu", progress: bool = True, dataset_options: dict | None = None,
                 model: str | None = None, max_pixels: int | None = None, shard_size: int = 1024):
    """:func:`score`'s work without the weight: ``(table, embeddings, fitted, samples)``, the placed
    table (with ``path``), the new images' embeddings and samples (:class:`~datasetequity.sources.Sample`) in
    its row order, and the bank's fitted estimator.
    ``out`` only says where the work folder goes when the bank's folder is read-only."""
    from .embed_config import EmbedConfig
    from .pipeline import DatasetEquity, embed_source

    for option, value in zip(SCORE_OPTIONS, (k, novelty_quantile)):
        option.check_value(value)
    folder = resolve_bank_folder(bank_folder)
    bank = LikelihoodBank.load(folder)
    info = bank.meta.get("model") or {}
    if not info.get("id"):
        raise ValueError(f"{folder / 'bank.json'} records no embedding model; only banks made by analyze can score images")
    if model is not None and model != info.get("model"):
        raise ValueError(f"the bank was embedded with {info.get('model')!r}; scoring with {model!r} would compare different spaces")
    run_options = {"device": device, "batch_size": batch_size, "workers": workers, "max_pixels": max_pixels, "shard_size": shard_size}
    EmbedConfig(**run_options)  # the caller's own options, refused as theirs
    try:
        config = EmbedConfig.from_record(info, **run_options)
    except (ValueError, TypeError) as error:
        raise type(error)(f"{folder / 'bank.json'}: the embedding model it records cannot be rebuilt: {error}; was bank.json "
                          "edited? Its model is the one the bank's embeddings were made with") from None
    fitted = DatasetEquity.load(folder)
    given = {k for k, v in (dataset_options or {}).items() if v is not None}
    dataset_options = source_options_for_scoring(bank.meta.get("source") or {}, dataset_options)
    source = _read_source(source, dataset_options, sorted(set(dataset_options) - given - {"dataset"}), folder)
    work = folder if _writable(folder) else _work_folder(folder, out)
    samples, new, result = embed_source(source, work, embed=config, progress=progress,
                                        errors_file="score_errors.csv", expected_model_id=info["id"])
    if result.interrupted:  # a table of the images done so far would pass for the whole source's
        raise KeyboardInterrupt(f"scoring interrupted after {result.embedded} new embeddings (kept in {work / 'store'}); "
                                "nothing written")
    if not samples:
        raise ValueError(f"no new image could be embedded; see {work / 'score_errors.csv'}")
    table = fitted.place(new, k=k, novelty_quantile=novelty_quantile, sample_ids=[s.sample_id for s in samples])
    table.insert(1, "path", [s.relpath for s in samples])
    return table, new, fitted, samples


# Options that choose the same thing together: one given means the other is not taken from the bank.
_TOGETHER = ({"split", "split_file"}, {"annotations", "images"})
# Options whose value decides which images make one sample's embedding: another value is another space.
# An object's crop (unit, context margin) is part of what its embedding sees.
_VIEW_OPTIONS = ("cameras", "unit", "context_margin")


def _option_value(key: str, value):
    if key == "cameras":
        return tuple(c.strip() for c in value.split(",") if c.strip()) if isinstance(value, str) else tuple(value)
    return value


def _shown(value) -> str:
    return ", ".join(value) if isinstance(value, tuple) else str(value)


def source_options_for_scoring(recorded: dict, given: dict | None) -> dict:
    """The options to read a scoring source with: those given, the rest from how the bank's
    own source was read (``bank.json``'s ``source``).

    Without ``dataset`` the bank's dataset is used when it was a registered dataset (not a
    plain folder or manifest, which are told apart by SOURCE itself). An option that decides
    which images make one sample (``cameras``) must equal the bank's: a sample made of other
    cameras would be compared with embeddings of another kind, so it is refused, as is a
    multi-camera bank scored from another kind of source.
    """
    from .sources import resolve_source  # noqa: F401 - registers the sources
    from .sources.registry import source_options

    given = {k: v for k, v in dict(given or {}).items() if v is not None}
    bank_dataset = recorded.get("name")
    if "dataset" not in given and bank_dataset not in (None, "folder", "manifest"):
        given["dataset"] = bank_dataset
    dataset = given.get("dataset")
    bank_unit = recorded.get("unit") or "frame"
    if given.get("unit") is not None and given["unit"] != bank_unit:
        raise ValueError(f"the bank's samples are {'objects (boxes)' if bank_unit == 'object' else 'whole frames'}; scoring with "
                         f"--unit {given['unit']} would compare {'crops' if given['unit'] == 'object' else 'whole frames'} with "
                         f"them, another space. Score with the bank's --unit {bank_unit} (the default)")
    if bank_unit == "object" and dataset != bank_dataset:
        raise ValueError(f"the bank's samples are objects, the boxes of a {bank_dataset} set cropped; images read as "
                         f"{dataset or 'a folder or manifest'} would be whole frames, another space. Score a {bank_dataset} "
                         f"set (--dataset {bank_dataset}, the default), whose boxes are cropped as the bank's were")
    if dataset is None or dataset != bank_dataset:
        views = recorded.get("cameras")
        if views is not None and len(views) > 1:
            raise ValueError(f"the bank's samples are the combined embeddings of cameras {', '.join(views)} ({bank_dataset}); "
                             f"images read as {dataset or 'a folder or manifest'} would be single images in another space. "
                             f"Score with --dataset {bank_dataset}")
        return given
    accepted = set(source_options(dataset))
    for key, value in recorded.items():
        if key not in accepted or value is None or key in given:
            continue
        if any(key in group and group & set(given) for group in _TOGETHER):
            continue
        given[key] = value
    for key in _VIEW_OPTIONS:
        if key in recorded and recorded[key] is not None and key in given:
            if _option_value(key, given[key]) != _option_value(key, recorded[key]):
                bank_value, value = (_shown(_option_value(key, v)) for v in (recorded[key], given[key]))
                raise ValueError(f"the bank's samples were read with {key} {bank_value}; scoring with {key} {value} would put "
                                 f"the images in another space. Score with the bank's {flag_name(key)} (the default)")
    return given


def _read_source(source, options: dict, from_bank: list, folder: Path):
    """``source`` read with ``options``; an option it refuses that came from ``bank.json`` (not
    from the caller) is said to come from there."""
    from .sources import resolve_source

    try:
        return resolve_source(source, **options)
    except (ValueError, TypeError) as error:
        if not from_bank:
            raise
        raise type(error)(f"{error} (read with the bank's own source options {', '.join(from_bank)}, from {folder / 'bank.json'}; "
                          "give them as options to read the new images otherwise)") from None


def _writable(folder: Path) -> bool:
    """Whether score may keep its lock, store and errors in the bank's folder (tried, not
    asked: permission bits do not tell for root or a read-only mount)."""
    import tempfile

    try:
        for place in (folder, folder / "store"):
            if place.is_dir():
                with tempfile.TemporaryFile(dir=place):
                    pass
        return True
    except OSError:
        return False


def _work_folder(folder: Path, out) -> Path:
    """Where score keeps its lock, store and errors when the bank's folder is read-only: beside ``out``."""
    if out is None:
        raise PermissionError(errno.EACCES, "the bank's folder cannot be written (score keeps its lock, new embeddings and "
                              "errors there); pass out= so that they go beside it", str(folder))
    out = Path(out)
    work = out.parent / f"{out.stem}.score"
    warnings.warn(f"{folder} cannot be written: the new embeddings, the lock and score_errors.csv go to {work}", UserWarning, stacklevel=3)
    return work


def check_k(k) -> None:
    """Refuse a neighbour count that is not an integer >= 1, naming --k."""
    check_positive_int(k, "k (--k)")
