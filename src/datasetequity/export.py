"""Exports of a bank in the forms training code reads, and import of the authors' pickle.

Pickles can run code when loaded: reading one (``bevformer`` infos, the authors' cluster
pickle) needs ``trust_pickle=True``; writing one (``dd3d``) is harmless.
"""

from __future__ import annotations

import inspect
import json
import pickle
from pathlib import Path

import numpy as np
import pandas as pd

from ._io import atomic_path, write_json_atomic
from ._registry import Registry
from .bank import LikelihoodBank
from .object_likelihoods import frame_summary, is_object_bank
from .options import Option
from .weights import DEFAULT_ETA, DEFAULT_GAMMA

__all__ = ["EXPORTERS", "EXPORT_FLAG_OPTIONS", "EXPORT_FORMATS", "dd3d_split_ids", "write_weights", "FILL_MISSING", "available", "export_options", "register_export", "cluster_info", "export_bank", "import_authors_pickle", "pickle_globals", "weight_columns"]

# Every export format: register(name, writer(bank, out, **its options) -> summary dict) adds one.
EXPORTERS = Registry("export format")
register_export = EXPORTERS.register
available = EXPORTERS.available
# What the dd3d export does with ids of the split that are not in the bank (skipped images).
FILL_MISSING = ("refuse", "common")
# The forks run Python 3.8 with numpy 1.x: protocol 3, and numpy's module paths of 1.x.
_PICKLE_PROTOCOL = 3


def likelihood_fraction(likelihood: float) -> tuple[int, int]:
    """Integers ``(a, b)`` with ``a / b == likelihood`` in Python's float division.

    A float in (0, 1] is an exact binary fraction; with a power-of-two denominator up to
    2**62 (an int64, whatever the reader stores it in) that is exact for every likelihood above
    2**-10. Below, the nearest fraction with a denominator up to 2**62 is taken when its quotient
    gives the float back (Python's int division is correctly rounded), else the quotient is
    within 2**-62 of it.

    >>> a, b = likelihood_fraction(0.000222)
    >>> a / b == 0.000222 and b <= 2**62
    True
    """
    from fractions import Fraction

    exact = Fraction(float(likelihood))
    if exact.denominator <= 2**62:
        return exact.numerator, exact.denominator
    nearest = exact.limit_denominator(2**62)
    if nearest.numerator > 0 and nearest.numerator / nearest.denominator == float(likelihood):
        return nearest.numerator, nearest.denominator
    return max(1, round(exact * 2**62)), 2**62


def cluster_info(bank: LikelihoodBank) -> dict:
    """``{sample_id: {'cluster_id', 'cluster_size', 'largest_cluster_size'}}`` with Python ints.

    The authors' forks read ``cluster_size / largest_cluster_size``. For the paper's
    estimator that is the cluster's size over the largest's, the bank's likelihood; for any
    other estimator (``--likelihood calibrated``, the default, and the others) the two integers are chosen so
    that the forks' expression gives the bank's likelihood exactly
    (:func:`likelihood_fraction`). An object bank's entries are keyed by frame: a frame's own
    entry is its rarest object's, and ``'objects'`` beside it holds ``{object_id: {...same
    keys, 'class', 'box', 'likelihood_in_class'}}`` (see :func:`_per_frame`).
    """
    table = bank.to_pandas()
    estimator = (bank.meta.get("parameters") or {}).get("likelihood", "cluster")
    if table["cluster_size"].isna().any():
        if estimator == "cluster":
            raise ValueError("this bank holds likelihoods without cluster sizes; the dd3d/bevformer formats need cluster sizes")
        # Fitted without clusters (clusters skip): each entry's two integers give its likelihood, its cluster id -1.
        table["cluster_size"] = table["largest_cluster_size"] = 1
    info = {}
    for sid, cid, size, largest, likelihood in zip(table["sample_id"], table["cluster_id"], table["cluster_size"],
                                                   table["largest_cluster_size"], table["likelihood"]):
        info[sid] = _entry(estimator, cid, size, largest, likelihood)
    return _per_frame(table, info) if is_object_bank(table) else info


def _entry(estimator: str, cluster_id, size, largest, likelihood) -> dict:
    if estimator != "cluster" or int(size) / int(largest) != float(likelihood):
        size, largest = likelihood_fraction(likelihood)
    return {"cluster_id": int(cluster_id), "cluster_size": int(size), "largest_cluster_size": int(largest)}


def _per_frame(table: pd.DataFrame, objects: dict) -> dict:
    """An object bank's entries regrouped by frame: each frame's own entry is its rarest
    object's (what the forks read), and ``'objects'`` holds every object's entry by its id,
    with its class, box and ``likelihood_in_class``."""
    frames = frame_summary(table).set_index("frame_id")
    info = {frame: {**objects[rarest], "objects": {}} for frame, rarest in frames["rarest_object"].items()}
    in_class = table["likelihood_in_class"] if "likelihood_in_class" in table else table["likelihood"]
    for sid, frame, name, x1, y1, x2, y2, value in zip(table["sample_id"], table["frame_id"], table["class"], table["x1"],
                                                       table["y1"], table["x2"], table["y2"], in_class):
        info[frame]["objects"][sid] = {**objects[sid], "class": str(name), "box": [float(x1), float(y1), float(x2), float(y2)],
                                       "likelihood_in_class": float(value)}
    return info


def _fill_missing(info: dict, split_ids, policy: str) -> tuple[dict, list[str]]:
    """Every id of ``split_ids`` in ``info``: ``refuse`` names the missing ones, ``common``
    gives them cluster_size = largest_cluster_size (likelihood 1, the lowest weight, what
    the authors' code gives a sample outside its bank) and cluster_id -1."""
    if policy not in FILL_MISSING:
        raise ValueError(f"fill_missing must be one of {FILL_MISSING}, got {policy!r}")
    missing = [sid for sid in dict.fromkeys(str(s) for s in split_ids) if sid not in info]
    if not missing:
        return info, []
    if policy == "refuse":
        shown = ", ".join(repr(m) for m in missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise ValueError(
            f"{len(missing)} id(s) of the split are not in the bank (skipped inputs, see errors.csv): {shown}. DD3D's loader "
            "stops with a KeyError at the first of them; pass --fill-missing common (fill_missing='common') to give them "
            "likelihood 1, the lowest weight")
    filled = dict(info)
    for sid in missing:
        filled[sid] = {"cluster_id": -1, "cluster_size": 1, "largest_cluster_size": 1}
    return filled, missing


def pickle_globals(data: bytes) -> list[tuple[str, str]]:
    """Every (module, name) a pickle refers to: what unpickling it will import."""
    import pickletools

    found = []
    strings: list = []
    for opcode, arg, _ in pickletools.genops(data):
        if opcode.name == "GLOBAL":
            module, name = arg.split(" ", 1)
            found.append((module, name))
        elif opcode.name in ("SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE"):
            strings.append(arg)
        elif opcode.name == "STACK_GLOBAL" and len(strings) >= 2:
            found.append((strings[-2], strings[-1]))
    return found


def _dumps_for_numpy1(obj) -> bytes:
    """Pickle ``obj`` so that Python 3.8 with numpy 1.x loads it.

    numpy 2 pickles arrays and scalars by ``numpy._core.*`` paths, which numpy 1.x lacks
    (its module is ``numpy.core``; numpy 2 still answers to that name). Protocol 3 writes
    each global as a GLOBAL opcode of plain text, rewritten here to the 1.x path.
    """
    import pickletools

    data = pickle.dumps(obj, protocol=_PICKLE_PROTOCOL)
    out = bytearray()
    last = 0
    for opcode, arg, pos in pickletools.genops(data):
        if opcode.name != "GLOBAL":
            continue
        module, name = arg.split(" ", 1)
        if module == "numpy._core" or module.startswith("numpy._core."):
            module = "numpy.core" + module[len("numpy._core"):]
        original = b"c" + arg.split(" ", 1)[0].encode() + b"\n" + name.encode() + b"\n"
        if data[pos:pos + len(original)] != original:  # a GLOBAL is always this text; anything else is a bug here
            raise RuntimeError(f"unexpected pickle layout at byte {pos}")
        out += data[last:pos] + b"c" + module.encode() + b"\n" + name.encode() + b"\n"
        last = pos + len(original)
    out += data[last:]
    private = sorted({f"{m}.{n}" for m, n in pickle_globals(bytes(out)) if m.startswith("numpy._")})
    if private:
        raise ValueError(f"the infos hold objects numpy 1.x cannot load ({', '.join(private)}); convert them to arrays or lists")
    return bytes(out)


def _untrusted(path: Path, trust_pickle: bool):
    if not trust_pickle:
        raise ValueError(
            f"refusing to open the pickle {path}: unpickling can run arbitrary code. "
            "Pass trust_pickle=True (--trust-pickle) if you made this file or trust its source."
        )
    if not path.is_file():
        raise FileNotFoundError(f"pickle {str(path)!r} does not exist")
    with open(path, "rb") as handle:
        try:
            return pickle.load(handle)  # noqa: S301 - the caller vouched for the file
        except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError, TypeError, ValueError) as error:
            raise ValueError(f"{path} is not a readable pickle (truncated or damaged?): {type(error).__name__}: {error}") from None


def export_bank(bank: LikelihoodBank, fmt: str, out, **options) -> dict:
    """Write ``bank`` as ``fmt`` to ``out``; return a summary of what was written.

    Each format takes its own keyword options (:func:`export_options`); one it does not take is
    refused by name, never ignored.

    Formats
    -------
    dd3d (``split_ids``, ``split_file``, ``folder``, ``fill_missing``)
        ``{id: {'cluster_id', 'cluster_size', 'largest_cluster_size'}}`` pickle, as the
        DD3D fork reads ``<KITTI3D root>/kitti_training_cluster_info.pkl``. It must cover
        every id of the training split (``split_ids``, or those of ``split_file``, else the
        bank's plus those its run skipped, from ``errors.csv`` in the bank's ``folder``:
        :func:`dd3d_split_ids`), since the fork looks every frame up: ``fill_missing``
        ``"refuse"`` (default) names the missing ids, ``"common"`` gives them likelihood 1.
    bevformer (``infos``, ``trust_pickle``)
        A copy of the mmdetection3d/BEVFormer info pickle ``infos`` in which every info
        whose ``token`` is in the bank carries ``info['cluster_info']``; the others are
        left without it (the fork then uses likelihood 1.0), and counted.

    Both pickles are written with protocol 3 and numpy 1.x module paths, so the forks'
    environments (Python 3.8, numpy 1.x) load them.
    coco (``annotations``, ``fill_missing``, ``eta``, ``gamma``)
        A copy of the COCO annotation file ``annotations`` in which every image carries
        ``"datasetequity": {"likelihood", "weight"}`` (GFL weight at ``eta``, ``gamma``), matched
        by image id, and the file a top-level ``"datasetequity"`` record of the estimator and
        the weight's parameters. An image of the file that is not in the bank is refused by
        name (``fill_missing="refuse"``) or gets likelihood 1, the lowest weight (``"common"``).
        From an object bank (``--unit object``) every *annotation* carries its own
        ``{"likelihood", "likelihood_in_class", "weight", "weight_in_class"}`` (matched by
        annotation id; one refused as too small is named, or filled with likelihood 1), and
        every image its rarest object's likelihood and weight and that object's id.
    csv, parquet (``eta``, ``gamma``)
        The bank table and a ``weight`` column, the GFL weight of ``likelihood`` at ``eta``,
        ``gamma`` (the shipped defaults unless given); an object bank's also ``weight_in_class``.
    json (``eta``, ``gamma``)
        ``{id: {likelihood, weight, probability, cluster_id, cluster_size, largest_cluster_size}}``.
    """
    if fmt not in EXPORTERS:
        raise ValueError(f"export format must be one of {tuple(EXPORTERS)}, got {fmt!r}")
    accepted = export_options(fmt)
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        takers = {name: [f for f in EXPORTERS if name in export_options(f)] for name in unknown}
        raise TypeError(f"the {fmt} export takes {', '.join(accepted) or 'no options'}, not "
                        + "; ".join(f"{name} (the {', '.join(fmts) or 'no'} export{'s' if len(fmts) > 1 else ''})" for name, fmts in takers.items()))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    return EXPORTERS[fmt](bank, out, **options)


def write_weights(bank: LikelihoodBank, out, *, eta: float = DEFAULT_ETA, gamma: float = DEFAULT_GAMMA) -> pd.DataFrame:
    """Write ``sample_id, likelihood, weight`` (the GFL weight at ``eta``, ``gamma``) to ``out``:
    Parquet for a ``.parquet`` name, else CSV; return the table. What ``datasetequity weights``
    writes."""
    table = bank.to_pandas()[["sample_id", "likelihood"]]
    table["weight"] = bank.weights(table["sample_id"], eta=eta, gamma=gamma)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        if out.suffix.lower() == ".parquet":
            table.to_parquet(tmp, index=False)
        else:
            table.to_csv(tmp, index=False)
    return table


def dd3d_split_ids(bank: LikelihoodBank, folder=None, split_file=None) -> list[str]:
    """The ids a dd3d export must cover (the fork looks every training frame up): the split
    file's, else the bank's and those the run that made it skipped, from ``errors.csv`` in its
    ``folder`` (refused when that file is not the one the run wrote). An object bank's export is
    keyed by frame: its frames, and the frames of the boxes it skipped."""
    import csv

    from .bank import file_digest
    from .sources.base import read_split_file

    if split_file is not None:
        return read_split_file(split_file)
    table = bank.to_pandas()
    objects = bank.unit == "object"
    ids = list(dict.fromkeys(table["frame_id"].astype(str))) if objects else list(bank.sample_ids)
    if folder is None:
        return ids
    errors = Path(folder) / "errors.csv"
    recorded = (bank.meta.get("files") or {}).get("errors.csv")
    if recorded is not None and (not errors.is_file() or file_digest(errors) != recorded):
        raise ValueError(f"{errors} is not the errors.csv the run that made this bank wrote (missing, or replaced by another "
                         "run): the ids it skipped cannot be known. Run analyze again, or pass --split-file")
    if errors.is_file():
        with open(errors, newline="", encoding="utf-8") as handle:
            skipped = [row["sample_id"] for row in csv.DictReader(handle)]
        ids += [sid.split(":", 1)[0] for sid in skipped] if objects else skipped
    return list(dict.fromkeys(ids))


def _export_dd3d(bank: LikelihoodBank, out: Path, split_ids=None, split_file=None, folder=None, fill_missing: str = "refuse") -> dict:
    if split_ids is not None and split_file is not None:
        raise ValueError("give split_ids or split_file, not both")
    if split_ids is None:
        split_ids = dd3d_split_ids(bank, folder, split_file)
    info, filled = _fill_missing(cluster_info(bank), split_ids, fill_missing)
    data = _dumps_for_numpy1(info)
    with atomic_path(out) as tmp:
        Path(tmp).write_bytes(data)
    return {"format": "dd3d", "samples": len(info), "filled": len(filled), "out": str(out)}


def weight_columns(table: pd.DataFrame, eta: float = DEFAULT_ETA, gamma: float = DEFAULT_GAMMA) -> dict:
    """The tabular exports' weight columns for a bank's table, in its row order: ``weight`` (GFL
    of ``likelihood``) and, for an object bank, ``weight_in_class``."""
    from .weights import check_gfl_parameters, generalized_focal_weight

    eta, gamma = check_gfl_parameters(eta, gamma)
    columns = {"weight": generalized_focal_weight(table["likelihood"].to_numpy(dtype=np.float64), eta=eta, gamma=gamma)}
    if "likelihood_in_class" in table:
        columns["weight_in_class"] = generalized_focal_weight(table["likelihood_in_class"].to_numpy(dtype=np.float64), eta=eta, gamma=gamma)
    return columns


def _export_csv(bank: LikelihoodBank, out: Path, eta: float = DEFAULT_ETA, gamma: float = DEFAULT_GAMMA) -> dict:
    table = bank.to_pandas()
    table = table.assign(**weight_columns(table, eta, gamma))
    with atomic_path(out) as tmp:
        table.to_csv(tmp, index=False)
    return {"format": "csv", "samples": len(table), "out": str(out)}


def _export_parquet(bank: LikelihoodBank, out: Path, eta: float = DEFAULT_ETA, gamma: float = DEFAULT_GAMMA) -> dict:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = bank.to_arrow()
    for name, values in weight_columns(bank.to_pandas(), eta, gamma).items():
        table = table.append_column(name, pa.array(values, type=pa.float64()))
    with atomic_path(out) as tmp:
        pq.write_table(table, tmp)
    return {"format": "parquet", "samples": table.num_rows, "out": str(out)}


def _export_json(bank: LikelihoodBank, out: Path, eta: float = DEFAULT_ETA, gamma: float = DEFAULT_GAMMA) -> dict:
    table = bank.to_pandas()
    weight = weight_columns(table, eta, gamma)["weight"]
    records = {}
    for row, row_weight in zip(table.itertuples(index=False), weight):
        size = getattr(row, "cluster_size")
        records[row.sample_id] = {
            "likelihood": float(row.likelihood),
            "weight": float(row_weight),
            "probability": None if pd.isna(row.probability) else float(row.probability),
            "cluster_id": int(row.cluster_id),
            "cluster_size": None if pd.isna(size) else int(size),
            "largest_cluster_size": None if pd.isna(row.largest_cluster_size) else int(row.largest_cluster_size),
        }
    write_json_atomic(out, records)
    return {"format": "json", "samples": len(table), "out": str(out)}


def _export_bevformer(bank: LikelihoodBank, out: Path, infos=None, trust_pickle: bool = False) -> dict:
    """A copy of the info pickle ``infos`` whose infos in the bank carry ``cluster_info``."""
    if infos is None:
        raise ValueError("the bevformer export needs the info pickle to annotate (--infos FILE.pkl)")
    data = _untrusted(Path(infos), trust_pickle)
    entries = data["infos"] if isinstance(data, dict) and "infos" in data else data
    if not isinstance(entries, list) or not all(isinstance(e, dict) and "token" in e for e in entries):
        raise ValueError(f"{infos}: expected dict(infos=[...]) or a list of info dicts, each with a 'token'")
    info = cluster_info(bank)
    annotated = 0
    for entry in entries:
        if entry["token"] in info:
            entry["cluster_info"] = dict(info[entry["token"]])
            annotated += 1
    payload = _dumps_for_numpy1(data)
    with atomic_path(out) as tmp:
        Path(tmp).write_bytes(payload)
    return {"format": "bevformer", "infos": len(entries), "annotated": annotated, "not_in_bank": len(entries) - annotated, "out": str(out)}


def _export_coco(bank: LikelihoodBank, out: Path, annotations=None, fill_missing: str = "refuse", eta: float = DEFAULT_ETA,
                 gamma: float = DEFAULT_GAMMA) -> dict:
    from .sources.coco import read_coco
    from .weights import check_gfl_parameters, generalized_focal_weight

    if annotations is None:
        raise ValueError("the coco export needs the annotation file to copy (--annotations instances_train.json)")
    if fill_missing not in FILL_MISSING:
        raise ValueError(f"fill_missing must be one of {FILL_MISSING}, got {fill_missing!r}")
    eta, gamma = check_gfl_parameters(eta, gamma)
    out, annotations = Path(out), Path(annotations)
    if out.resolve() == annotations.resolve() or (out.exists() and annotations.exists() and out.samefile(annotations)):
        raise ValueError(f"--out {str(out)!r} is the annotation file itself; the export writes a copy and never touches the "
                         "original: name another file")
    data = read_coco(annotations)
    table = bank.to_pandas()
    if is_object_bank(table):
        return _export_coco_objects(table, bank.meta, out, annotations, data, fill_missing, eta, gamma)
    likelihood = dict(zip(bank.sample_ids, bank.likelihood(bank.sample_ids).tolist()))
    missing = [str(image["id"]) for image in data["images"] if str(image["id"]) not in likelihood]
    if missing and fill_missing == "refuse":
        shown = ", ".join(missing[:10]) + (f" and {len(missing) - 10} more" if len(missing) > 10 else "")
        raise ValueError(f"{len(missing)} image(s) of {annotations} are not in the bank (skipped? see errors.csv): {shown}. "
                         "Pass --fill-missing common to give them likelihood 1 (the lowest weight).")
    for image in data["images"]:
        value = likelihood.get(str(image["id"]), 1.0)
        image["datasetequity"] = {"likelihood": float(value), "weight": float(generalized_focal_weight(value, eta=eta, gamma=gamma))}
    data["datasetequity"] = {"estimator": (bank.meta.get("parameters") or {}).get("likelihood", "cluster"), "eta": eta,
                             "gamma": gamma, "weight": "(eta + (1 - likelihood) ** gamma) / (eta + 1)", "filled": len(missing)}
    _write_json_compact(out, data)
    return {"format": "coco", "images": len(data["images"]), "filled": len(missing), "out": str(out)}


def _export_coco_objects(bank_table: pd.DataFrame, meta, out: Path, annotations: Path, data: dict, fill_missing: str,
                         eta: float, gamma: float) -> dict:
    """An object bank's COCO export: every annotation carries its own likelihoods and weight,
    every image its rarest object's (the frame summary); an annotation not in the bank (a box
    refused as too small) is refused by id or, with ``fill_missing="common"``, gets likelihood 1."""
    from .weights import generalized_focal_weight

    table = bank_table.set_index("sample_id")
    listed = [a for a in data.get("annotations", []) if isinstance(a, dict) and "id" in a]
    missing = [str(a["id"]) for a in listed if str(a["id"]) not in table.index]
    if missing and fill_missing == "refuse":
        shown = ", ".join(missing[:10]) + (f" and {len(missing) - 10} more" if len(missing) > 10 else "")
        raise ValueError(f"{len(missing)} annotation(s) of {annotations} are not in the object bank (too small? see errors.csv): "
                         f"{shown}. Pass --fill-missing common to give them likelihood 1 (the lowest weight).")
    weigh = lambda value: float(generalized_focal_weight(value, eta=eta, gamma=gamma))  # noqa: E731
    for annotation in listed:
        key = str(annotation["id"])
        overall = float(table.at[key, "likelihood"]) if key in table.index else 1.0
        in_class = float(table.at[key, "likelihood_in_class"]) if key in table.index and "likelihood_in_class" in table else overall
        annotation["datasetequity"] = {"likelihood": overall, "likelihood_in_class": in_class, "weight": weigh(overall),
                                       "weight_in_class": weigh(in_class)}
    frames = frame_summary(bank_table).set_index("frame_id")
    without = 0
    for image in data["images"]:
        key = str(image["id"])
        without += key not in frames.index
        value = float(frames.at[key, "likelihood"]) if key in frames.index else 1.0
        image["datasetequity"] = {"likelihood": value, "weight": weigh(value), "rarest_object": frames.at[key, "rarest_object"]
                                  if key in frames.index else None}
    data["datasetequity"] = {"unit": "object", "estimator": (meta.get("parameters") or {}).get("likelihood", "cluster"),
                             "eta": eta, "gamma": gamma, "weight": "(eta + (1 - likelihood) ** gamma) / (eta + 1)",
                             "image_likelihood": "the lowest likelihood of the image's objects (1 for an image without any)",
                             "filled": len(missing), "images_without_objects": without}
    _write_json_compact(out, data)
    return {"format": "coco", "unit": "object", "annotations": len(listed), "images": len(data["images"]), "filled": len(missing),
            "out": str(out)}


def _write_json_compact(path: Path, data) -> None:
    """JSON as annotation files are written: compact, UTF-8 (no \\u escapes), written to disk in
    chunks as it is encoded (never the whole text in memory), atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as handle:
            json.dump(data, handle, ensure_ascii=False, separators=(",", ":"), allow_nan=False)


def import_authors_pickle(path, *, trust_pickle: bool = False) -> LikelihoodBank:
    """A bank from the authors' cluster pickle ``{id: {'cluster_id', 'cluster_size', 'largest_cluster_size'}}``."""
    path = Path(path)
    data = _untrusted(path, trust_pickle)
    if not isinstance(data, dict) or not data:
        raise ValueError(f"{path}: expected a non-empty dict of sample id -> cluster info, got {type(data).__name__}")
    ids, cids, sizes, largest = [], [], [], []
    for key, value in data.items():
        try:
            ids.append(str(key))
            cids.append(int(value["cluster_id"]))
            sizes.append(int(value["cluster_size"]))
            largest.append(int(value["largest_cluster_size"]))
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{path}: entry {key!r} lacks integer 'cluster_id', 'cluster_size', 'largest_cluster_size'") from None
    sizes_a, largest_a = np.asarray(sizes), np.asarray(largest)
    if (sizes_a < 1).any() or (sizes_a > largest_a).any():
        row = int(np.flatnonzero((sizes_a < 1) | (sizes_a > largest_a))[0])
        raise ValueError(f"{path}: entry {ids[row]!r} has cluster_size {sizes[row]} outside [1, largest_cluster_size={largest[row]}]")
    return LikelihoodBank.from_columns(
        ids, cluster_id=cids, cluster_size=sizes_a, largest_cluster_size=largest_a, likelihood=sizes_a / largest_a,
        probability=sizes_a / len(ids), is_noise=np.asarray(cids) < 0, meta={"source": {"name": "authors-pickle", "file": str(path)}})


# One writer per format; the keyword options each takes are its writer's own parameters.
for _name, _writer in (("dd3d", _export_dd3d), ("bevformer", _export_bevformer), ("coco", _export_coco), ("csv", _export_csv),
                       ("json", _export_json), ("parquet", _export_parquet)):
    EXPORTERS.register(_name, _writer)
del _name, _writer


def export_options(fmt: str) -> tuple[str, ...]:
    """The keyword options the ``fmt`` export takes: its writer's parameters after ``bank, out``."""
    return tuple(inspect.signature(EXPORTERS.get_entry(fmt)).parameters)[2:]


EXPORT_FORMATS = tuple(EXPORTERS)  # the built-in formats, in the CLI's order

# The export command's options: the format, and each writer's own (export_options(fmt) says which
# format takes which). trust_pickle is also import-pkl's.
EXPORT_FLAG_OPTIONS = (
    Option("fmt", None, "str", "output format", choices=EXPORT_FORMATS, flag="--format", required=True),
    Option("infos", None, "path", "bevformer: the info pkl to annotate (a pickle: needs --trust-pickle)", parse=Path),
    Option("trust_pickle", False, "bool", "allow reading a pickle (pickles can run code when loaded)", switch="on"),
    Option("split_file", None, "path", "dd3d: the training split's ids (e.g. mv3d_kitti_splits/train.txt), every one of which "
           "must be in the export", parse=Path, default_text="the bank's ids and the ids it skipped, from errors.csv beside it"),
    Option("fill_missing", "refuse", "str", "dd3d, coco: ids of the split (or images of the annotation file) that are not in the "
           "bank (skipped images): refuse and name them, or give them likelihood 1, the lowest weight, as the authors' code "
           "does for unknown samples", choices=FILL_MISSING),
    Option("annotations", None, "path", "coco: the annotation file to copy, each image gaining datasetequity.likelihood and "
           ".weight", parse=Path),
)
