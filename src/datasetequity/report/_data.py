"""What the report and the figures show, computed once from a bank: plain Python data."""

from __future__ import annotations

import base64
import csv
import io
from pathlib import Path

import numpy as np
import pandas as pd

from .._validation import check_positive_int
from ..bank import CORE_COLUMNS, LikelihoodBank
from ..likelihood_estimators import ESTIMATOR_MEANINGS
from ..object_likelihoods import is_object_bank
from ..options import Option
from ..weights import DEFAULT_ETA, DEFAULT_GAMMA, TAIL_BELOW, generalized_focal_weight, tail_share

__all__ = ["REPORT_OPTIONS", "ReportLimits", "load_thumbnail", "report_data"]

STANDARD_CURVES = [(0.0, 2.0), (0.5, 2.0), (1.0, 5.0), (3.0, 5.0)]


def _check_count(name: str):
    def check(value) -> None:
        check_positive_int(value, name, minimum=0)

    return check


# The report's own options (beside the weight's, whose curve it highlights).
REPORT_OPTIONS = (
    Option("max_points", 20_000, "int", "most points drawn in the scatter; the rarest are always kept", parse=int,
           check=_check_count("max_points")),
    Option("thumbnails", 400, "int", "most scatter points with a hover thumbnail", parse=int, check=_check_count("thumbnails")),
)


class ReportLimits:
    """Bounds that keep a report's size in check (see docs/report.md).

    max_points : points drawn in the scatter (the rarest are always kept)
    max_hover_thumbnails : scatter points that show a thumbnail on hover, 64 px
    gallery_clusters, gallery_images : rarest/largest clusters shown, images per row, 112 px
    """

    def __init__(self, max_points=20_000, max_hover_thumbnails=400, gallery_clusters=5, gallery_images=8):
        flags = {"max_points": "--max-points", "max_hover_thumbnails": "--thumbnails", "gallery_clusters": None, "gallery_images": None}
        for name, value in (("max_points", max_points), ("max_hover_thumbnails", max_hover_thumbnails),
                            ("gallery_clusters", gallery_clusters), ("gallery_images", gallery_images)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                flag = f" ({flags[name]})" if flags[name] else ""
                raise ValueError(f"{name}{flag} must be an integer >= 0, got {value!r}")
        self.max_points, self.max_hover_thumbnails = max_points, max_hover_thumbnails
        self.gallery_clusters, self.gallery_images = gallery_clusters, gallery_images


def image_root(bank: LikelihoodBank) -> Path | None:
    root = (bank.meta.get("source") or {}).get("root")
    return Path(root) if root else None


def load_thumbnail(root: Path | None, relpath, size: int, member: tuple | None = None, box: tuple | None = None,
                   margin: float = 0.0):
    """A JPEG thumbnail (bytes) of the bank row's image, or None if it cannot be read.

    ``member`` is ``(row_group, row)`` for an image stored inside a Parquet file (Waymo);
    banks of format 1 wrote that as ``"file.parquet#row_group:row"``, still read here.
    ``box`` (x1, y1, x2, y2) shows that box of the image, grown by ``margin`` as the object
    sample's crop was.
    """
    from ..image_decode import DecodeError, decode_image

    if relpath is None or (isinstance(relpath, float) and np.isnan(relpath)):
        return None
    relpath = str(relpath)

    def resolve(name: str) -> Path:
        return Path(name) if Path(name).is_absolute() or root is None else root / name

    try:
        path = resolve(relpath)
        if member is None and not path.exists() and "#" in relpath:
            name, position = relpath.rsplit("#", 1)
            if resolve(name).is_file() and ":" in position:
                path, member = resolve(name), tuple(int(v) for v in position.split(":"))
        if member is not None:
            import pyarrow.parquet as pq

            group, row = member
            with pq.ParquetFile(path) as handle:
                column = next(c for c in handle.schema_arrow.names if c.endswith("].image"))
                data = handle.read_row_group(int(group), columns=[column]).column(0)[int(row)].as_py()
            image = decode_image(data, draft_size=None if box else (size, size))
        else:
            image = decode_image(path, draft_size=None if box else (size, size))
        if box is not None:
            from ..sources.objects import crop_window

            image = image.crop(crop_window(box, margin, *image.size))
    except (DecodeError, OSError, ValueError, StopIteration, IndexError):
        return None
    image.thumbnail((size, size))
    buffer = io.BytesIO()
    image.save(buffer, "JPEG", quality=72)
    return buffer.getvalue()


def _disagreements(table: pd.DataFrame, root, per_group: int, rare_share: float = 0.05) -> dict:
    """Where the computed estimators disagree: samples one calls rare (its lowest
    ``rare_share``) and another calls common (at or above its median), rarest first."""
    from ..bank import ESTIMATOR_COLUMNS
    from ..likelihood_estimators import LOWER_OF

    names = [c[len("likelihood_"):] for c in ESTIMATOR_COLUMNS if c in table]
    out = {"computed": names, "groups": []}
    if len(names) < 2 or len(table) < 4:
        return out
    values = {name: table[f"likelihood_{name}"].to_numpy(dtype=float) for name in names}
    rare = {name: v <= np.quantile(v, rare_share) for name, v in values.items()}
    common = {name: v >= np.median(v) for name, v in values.items()}
    for a in names:
        for b in names:
            if a == b or a in LOWER_OF.get(b, ()) or b in LOWER_OF.get(a, ()):  # a lower-of and its parts agree by construction
                continue
            chosen = np.flatnonzero(rare[a] & common[b])
            if not chosen.size:
                continue
            chosen = chosen[np.argsort(values[a][chosen], kind="stable")]
            images = [{"id": str(table["sample_id"].iloc[i]),
                       "values": {name: round(float(values[name][i]), 4) for name in names},
                       "src": data_uri(_row_thumbnail(root, table, i, 112)) if per_group else None}
                      for i in chosen[: max(per_group, 8)]]
            out["groups"].append({"rare_by": a, "common_by": b, "count": int(chosen.size), "images": images})
    return out


def _row_thumbnail(root, table, i: int, size: int, whole_frame: bool = False):
    """The thumbnail of row ``i``: its image, or for an object its crop (``whole_frame``: its frame)."""
    box = None
    if not whole_frame and is_object_bank(table):
        box = tuple(float(table[k].iloc[i]) for k in ("x1", "y1", "x2", "y2"))
    return load_thumbnail(root, table["path"].iloc[i], size, _member(table, i), box=box, margin=table.attrs.get("context_margin", 0.0))


def _objects(table, root, limits: ReportLimits, thumbnails: bool) -> dict | None:
    """An object bank's rarest objects per class (by likelihood within the class), each with its frame."""
    if not is_object_bank(table):
        return None
    column = "likelihood_in_class" if "likelihood_in_class" in table else "likelihood"
    classes = []
    counts = table["class"].astype(str).value_counts()
    for name in counts.index[:20]:
        rows = table[table["class"].astype(str) == name].nsmallest(limits.gallery_images, column, keep="first")
        objects = []
        for i in (table.index.get_loc(k) for k in rows.index):
            objects.append({"id": str(table["sample_id"].iloc[i]), "frame_id": str(table["frame_id"].iloc[i]),
                            "likelihood": float(table["likelihood"].iloc[i]), "likelihood_in_class": float(table[column].iloc[i]),
                            "src": data_uri(_row_thumbnail(root, table, i, 112)) if thumbnails else None,
                            "frame_src": data_uri(_row_thumbnail(root, table, i, 160, whole_frame=True)) if thumbnails else None})
        classes.append({"class": str(name), "count": int(counts[name]), "objects": objects})
    return {"column": column, "classes": classes, "frames": int(table["frame_id"].nunique()), "shown": len(classes),
            "all_classes": int(len(counts))}


def _member(table, i: int):
    if "row_group" not in table or "row" not in table:
        return None
    group, row = table["row_group"].iloc[i], table["row"].iloc[i]
    return None if pd.isna(group) or pd.isna(row) else (int(group), int(row))


def data_uri(data: bytes | None) -> str | None:
    return None if data is None else "data:image/jpeg;base64," + base64.b64encode(data).decode()


def _read_errors(folder: Path | None) -> list[dict]:
    if folder is None or not (folder / "errors.csv").is_file():
        return []
    with open(folder / "errors.csv", encoding="utf-8", newline="") as handle:
        return list(csv.DictReader(handle))


def _attribute_tables(bank: LikelihoodBank) -> list[dict]:
    from ..explain import explain

    table = bank.to_pandas()
    out = []
    for column in table.columns:
        if column in CORE_COLUMNS:
            continue
        values = table[column]
        if values.map(lambda v: isinstance(v, (list, dict, np.ndarray))).any():
            continue
        distinct = values.astype("string").nunique(dropna=False)
        if not 2 <= distinct <= 12:
            continue
        shares = explain(bank, column)
        out.append({
            "column": column,
            "bands": shares.index.tolist(),
            "values": [c for c in shares.columns if c != "samples"],
            "samples": shares["samples"].astype(int).tolist(),
            "shares": shares.drop(columns="samples").fillna(0).round(4).values.tolist(),
        })
    return out


def _scatter(table, root, limits: ReportLimits, seed: int, thumbnails: bool) -> dict:
    """The scatter's points: the rarest always, then a seeded random share of the rest; hover
    thumbnails for the rarest and a seeded share."""
    n = len(table)
    order = np.argsort(table["likelihood"].to_numpy(), kind="stable")
    if n > limits.max_points:
        rare = order[: limits.max_points // 2]
        rest = np.setdiff1d(np.arange(n), rare)
        keep = np.sort(np.concatenate([rare, np.random.default_rng(seed).choice(rest, limits.max_points - rare.size, replace=False)]))
    else:
        keep = np.arange(n)
    has_z = table["z"].notna().all()
    xyz = table[["x", "y", "z"]].to_numpy(dtype=float)
    if not np.isfinite(xyz[:, :2]).all():
        xyz = np.zeros((n, 3))
        has_z = False
    hover = set(order[: limits.max_hover_thumbnails // 2].tolist())
    hover |= set(np.random.default_rng(seed + 1).choice(keep, min(keep.size, limits.max_hover_thumbnails - len(hover)), replace=False).tolist())
    thumbs: list[str] = []
    points = []
    for i in keep.tolist():
        thumb = -1
        if thumbnails and i in hover:
            uri = data_uri(_row_thumbnail(root, table, i, 64))
            if uri:
                thumb = len(thumbs)
                thumbs.append(uri)
        points.append([round(float(xyz[i, 0]), 3), round(float(xyz[i, 1]), 3), round(float(xyz[i, 2]), 3) if has_z else None,
                       int(table["cluster_id"].iloc[i]), round(float(table["likelihood"].iloc[i]), 5), str(table["sample_id"].iloc[i]), thumb])
    return {"points": points, "thumbnails": thumbs, "shown": int(keep.size), "total": n, "three_d": bool(has_z)}


def _galleries(bank: LikelihoodBank, table, root, limits: ReportLimits, thumbnails: bool) -> dict:
    """The galleries: the rarest samples by the bank's likelihood, the rarest and largest clusters, the noise."""
    clusters = bank.cluster_table()
    noise = table[table["is_noise"].astype(bool)] if "is_noise" in table else table.iloc[:0]

    def gallery(rows, label):
        out = []
        for cluster_id, size, likelihood in rows:
            members = table[table["cluster_id"] == cluster_id] if cluster_id is not None else noise
            images = []
            for i in members.head(limits.gallery_images).index:
                images.append({"id": str(table["sample_id"].iloc[i]), "likelihood": float(table["likelihood"].iloc[i]),
                               "src": data_uri(_row_thumbnail(root, table, i, 112)) if thumbnails else None})
            out.append({"cluster": cluster_id, "size": int(size), "likelihood": float(likelihood), "label": label, "images": images})
        return out
    rare_rows = [(int(r.cluster_id), int(r.size), float(r.likelihood)) for r in clusters.head(limits.gallery_clusters).itertuples()]
    big_rows = [(int(r.cluster_id), int(r.size), float(r.likelihood)) for r in clusters.tail(min(3, len(clusters))).iloc[::-1].itertuples()]
    galleries = {"rarest": gallery(rare_rows, "rarest"), "largest": gallery(big_rows, "largest")}
    # The rarest samples by the bank's own likelihood, whatever made it: the page's first gallery.
    rarest = table.nsmallest(limits.gallery_images * 2, "likelihood", keep="first")
    galleries["rarest_samples"] = [{"id": str(table["sample_id"].iloc[i]), "likelihood": float(table["likelihood"].iloc[i]),
                                    "cluster": int(table["cluster_id"].iloc[i]),
                                    "src": data_uri(_row_thumbnail(root, table, i, 112)) if thumbnails else None}
                                   for i in (table.index.get_loc(k) for k in rarest.index)]
    if len(noise):
        galleries["noise"] = gallery([(None, len(noise), float(noise["likelihood"].mean()))], "noise")
    return galleries


def report_data(bank: LikelihoodBank, *, folder: Path | None = None, limits: ReportLimits | None = None,
                eta: float = DEFAULT_ETA, gamma: float = DEFAULT_GAMMA, seed: int = 0, thumbnails: bool = True) -> dict:
    """Everything a report shows, as JSON-ready Python data; a bank fitted without its clusters is refused."""
    if not bank.has_clusters:
        raise ValueError("this bank was fitted without the t-SNE and the clusters (clusters 'skip': analyze --no-report chooses it "
                         "when the likelihood is not made from the clusters), and the report draws both: run analyze again "
                         "with --clusters fit, or without --no-report (the stored embeddings are reused, nothing is embedded again)")
    limits = limits or ReportLimits()
    table = bank.to_pandas()
    table.attrs["context_margin"] = float((bank.meta.get("source") or {}).get("context_margin") or 0.0)
    n = len(table)
    root = image_root(bank)
    counts = bank.counts()
    params = bank.meta.get("parameters", {})

    scatter = _scatter(table, root, limits, seed, thumbnails)
    galleries = _galleries(bank, table, root, limits, thumbnails)

    estimators = _disagreements(table, root, limits.gallery_images if thumbnails else 0)
    estimators["chosen"] = params.get("likelihood", "cluster")
    chosen = estimators["chosen"]
    meaning = (bank.meta.get("likelihood_meaning") or {}).get("meaning") or ESTIMATOR_MEANINGS.get(chosen, "")
    estimators["meaning"] = meaning

    edges = np.linspace(0, 1, 21)
    hist, _ = np.histogram(table["likelihood"], bins=edges)
    clusters = bank.cluster_table()
    sizes = clusters["size"].to_numpy() if len(clusters) else np.array([], dtype=int)
    size_edges = np.unique(np.geomspace(1, max(int(sizes.max()) if sizes.size else 1, 2) + 1, 16).astype(int))
    size_hist, _ = np.histogram(sizes, bins=size_edges)
    curves = [(eta, gamma)] + [c for c in STANDARD_CURVES if c != (eta, gamma)]
    p = np.linspace(0, 1, 101)
    errors = _read_errors(folder)
    # A ranking is not a weight: how much of the training signal the samples the likelihood calls rare get.
    likelihoods = table["likelihood"].to_numpy(dtype=np.float64)
    tail = {"below": TAIL_BELOW, "samples": int(np.sum(likelihoods < TAIL_BELOW)),
            "weight_share": tail_share(likelihoods, eta=eta, gamma=gamma) if n else 0.0}
    return {
        "title": f"datasetequity report: {counts['samples']} samples",
        "summary": {
            "samples": counts["samples"], "clusters": counts["clusters"], "noise": counts["noise"],
            "noise_fraction": counts["noise"] / max(counts["samples"], 1), "eps": params.get("eps"), "eps_source": params.get("eps_source"),
            "skipped": len(errors) if errors else bank.meta.get("skipped_inputs", 0),
            "created": bank.meta.get("created"), "model": (bank.meta.get("model") or {}).get("id"),
            "source": bank.meta.get("source"), "parameters": params, "warnings": bank.meta.get("warnings", []),
        },
        "scatter": scatter,
        "likelihood_histogram": {"edges": edges.round(3).tolist(), "counts": hist.tolist()},
        "cluster_sizes": {"edges": size_edges.tolist(), "counts": size_hist.tolist(), "sizes": sizes.tolist()[:2000]},
        "weights": {"chosen": [eta, gamma], "tail": tail, "curves": [{"eta": e, "gamma": g, "p": p.round(3).tolist(),
                                                        "w": generalized_focal_weight(p, eta=e, gamma=g).round(5).tolist()} for e, g in curves]},
        "galleries": galleries,
        "objects": _objects(table, root, limits, thumbnails),
        "estimators": estimators,
        "attributes": _attribute_tables(bank),
        "errors": {"total": len(errors), "rows": errors[:200]},
    }
