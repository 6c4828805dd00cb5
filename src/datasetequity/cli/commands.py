"""What each command does once its flags are parsed (``COMMANDS``: name -> runner)."""

from __future__ import annotations

import sys
import time

import numpy as np

from .._validation import flag_name
from ..weights import TAIL_BELOW

from .config import save_config
from .parser import SOURCE_FLAGS
from .summary import print_summary


def _report_options(args) -> dict:
    from ..report import ReportLimits

    return {"eta": args.eta, "gamma": args.gamma,
            "limits": ReportLimits(max_points=args.max_points, max_hover_thumbnails=args.thumbnails)}


def _fit_options(args) -> dict:
    from ..pipeline import DatasetEquity

    return {k: getattr(args, k) for k in DatasetEquity().get_params()}


def _embed_config(args):
    """The run's EmbedConfig from the flags (and --config); checked here, before any work."""
    from ..embed_config import EmbedConfig

    if getattr(args, "weights", None) is not None:
        print("datasetequity: warning: --weights is now --checkpoint (the loss weights keep the word); "
              "--weights will be removed in the next release", file=sys.stderr)
        if args.checkpoint is None:
            args.checkpoint = args.weights
    return EmbedConfig.from_namespace(args)


def _dataset_options(args, *, needs_dataset: bool = True) -> dict:
    """The source options the flags give; without ``--dataset`` they are refused (``needs_dataset``;
    score takes its dataset from the bank instead)."""
    from ..sources import resolve_source  # noqa: F401 - registers the sources

    options = {}
    if args.dataset:
        options["dataset"] = args.dataset
    for flag, key in SOURCE_FLAGS:
        value = getattr(args, flag, None)
        if value is not None:
            options[key] = value
    given = [flag_name(flag).replace('dataset-', '') for flag, key in SOURCE_FLAGS
             if getattr(args, flag, None) is not None and key != "allow_outside_root"]
    if given and not args.dataset and needs_dataset:
        raise ValueError(f"{', '.join(given)} needs --dataset")
    return options


def _run_analyze(args) -> int:
    from ..fit_options import resolve_clusters
    from ..pipeline import analyze

    config = _embed_config(args)
    fit_options = _fit_options(args)
    if fit_options["clusters"] == "skip" and args.report:
        raise ValueError("--clusters skip fits no clusters and no t-SNE, which the report draws: add --no-report, or leave "
                         "--clusters at auto")
    # auto: without a report, a likelihood not made from the clusters needs neither them nor the t-SNE
    fit_options["clusters"] = resolve_clusters(fit_options, report=args.report)
    result = analyze(args.source, args.out, embed=config, dataset_options=_dataset_options(args), progress=not args.quiet,
                     **fit_options)
    if result.interrupted:  # nothing of the run's outputs is replaced: only the store holds the new work
        print(f"interrupted: {result.embedded} images embedded and kept under {args.out}; run the same command to resume", file=sys.stderr)
        return 130
    save_config(args.out, args, config)
    if args.report:
        from ..report import write_report

        start = time.perf_counter()
        write_report(result.bank, args.out / "report.html", folder=args.out, **_report_options(args))
        result.timings["report"] = time.perf_counter() - start
    if not args.quiet:
        print_summary(result.bank, result.timings, errors=len(result.errors), embedded=result.embedded, reused=result.reused, out=args.out)
    return 0


def _run_embed(args) -> int:
    from ..pipeline import embed_source
    from ..pipeline.embed_folder import export_embeddings, write_embed_folder

    config = _embed_config(args)
    samples, embeddings, result = embed_source(args.source, args.out, embed=config, dataset_options=_dataset_options(args),
                                               progress=not args.quiet)
    if result.interrupted:  # a sample list of the images done so far would be taken for the whole source
        print(f"interrupted: {result.embedded} images embedded and kept in {args.out / 'store'}; no sample list or export "
              "written. Run the same command to resume", file=sys.stderr)
        return 130
    write_embed_folder(args.out, samples, result)
    save_config(args.out, args, config)
    if args.export:
        export_embeddings(args.export, samples, embeddings)
    if not args.quiet:
        print(f"embedded {result.embedded} new, {result.reused} reused, {len(result.errors)} skipped (errors.csv) "
              f"into {args.out / 'store' / result.model_id}")
    return 0


def _run_cluster(args) -> int:
    from ..embedding.precomputed import load_precomputed
    from ..pipeline.embed_folder import read_embed_folder
    from ..pipeline import fit_bank

    from ..pipeline import DatasetEquity

    estimator = DatasetEquity(**_fit_options(args)).validate()  # checked before any embedding is read
    start = time.perf_counter()
    metadata = None
    if args.embeddings.is_dir():
        ids, embeddings, paths, meta, fingerprints = read_embed_folder(args.embeddings)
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
    from .._lock import RunLock

    with RunLock(args.out):
        bank = fit_bank(ids, embeddings, args.out, paths=paths, metadata=metadata, meta=meta, timings=timings, estimator=estimator)
    save_config(args.out, args)
    if not args.quiet:
        print_summary(bank, timings, out=args.out)
    return 0


def _run_weights(args) -> int:
    from ..bank import LikelihoodBank
    from ..export import write_weights

    bank = LikelihoodBank.load(args.bank)
    chosen = ""
    if args.tail_share is not None:
        args.eta = bank.eta_for_tail_share(args.tail_share, gamma=args.gamma, eta_max=args.eta)
        chosen = f" (chosen for a {args.tail_share:g} tail share; pass --eta {args.eta:.6g} to score and export for the same curve)"
    table = write_weights(bank, args.out, eta=args.eta, gamma=args.gamma)
    spread = f"; range {table['weight'].min():.4f}-{table['weight'].max():.4f}" if len(table) else "; the bank is empty"
    tail = bank.tail_share(eta=args.eta, gamma=args.gamma)
    below = int((table["likelihood"] < TAIL_BELOW).sum())
    print(f"wrote {len(table)} weights (eta={args.eta:.6g}{chosen}, gamma={args.gamma}{spread}) to {args.out}\n"
          f"{below} samples have L < {TAIL_BELOW:g}; they hold {tail:.1%} of the total weight")
    return 0


def _run_export(args) -> int:
    from ..bank import LikelihoodBank, resolve_bank_folder
    from ..export import export_bank

    bank = LikelihoodBank.load(args.bank)
    if args.fmt != "dd3d" and args.split_file is not None:
        raise ValueError("--split-file applies to --format dd3d only")
    elif args.fill_missing != "refuse" and args.fmt not in ("dd3d", "coco"):
        raise ValueError("--fill-missing applies to --format dd3d and coco only")
    if args.annotations is not None and args.fmt != "coco":
        raise ValueError("--annotations applies to --format coco only")
    from ..export import export_options

    accepted = export_options(args.fmt)
    given = [name for name in ("eta", "gamma", "infos", "trust_pickle") if name in getattr(args, "given", ()) and name not in accepted]
    if given:
        flags = ", ".join(flag_name(name) for name in given)
        raise ValueError(f"{flags} {'does' if len(given) == 1 else 'do'} not apply to --format {args.fmt} (--eta and --gamma make the weight of "
                         "--format coco, csv, json and parquet; --infos and --trust-pickle read the info pkl of --format bevformer); drop them")
    values = {"infos": args.infos, "trust_pickle": args.trust_pickle, "split_ids": None, "split_file": args.split_file,
              "folder": resolve_bank_folder(args.bank), "fill_missing": args.fill_missing,
              "annotations": args.annotations, "eta": args.eta, "gamma": args.gamma}
    summary = export_bank(bank, args.fmt, args.out, **{name: values[name] for name in accepted})
    details = ", ".join(f"{k} {v}" for k, v in summary.items() if k not in ("format", "out"))
    print(f"wrote {args.fmt} export to {args.out} ({details})")
    return 0


def _run_import(args) -> int:
    from ..export import import_authors_pickle

    from .._lock import RunLock

    bank = import_authors_pickle(args.pickle, trust_pickle=args.trust_pickle)
    with RunLock(args.out):  # the folder may be a run's, in use by an analyze
        bank.save(args.out)
    counts = bank.counts()
    print(f"imported {counts['samples']} samples in {counts['clusters']} clusters into {args.out / 'bank.parquet'}")
    return 0


def _run_explain(args) -> int:
    import pandas as pd

    from ..bank import LikelihoodBank
    from ..explain import explain

    try:
        edges = [float(e) for e in args.bands.split(",") if e.strip()]
    except ValueError:
        raise ValueError(f"--bands must be comma-separated numbers, got {args.bands!r}") from None
    table = explain(LikelihoodBank.load(args.bank), args.by, edges)
    with pd.option_context("display.max_columns", 50, "display.width", 160, "display.float_format", "{:.3f}".format):
        print(table.to_string())
    if args.out:
        from .._io import atomic_path

        with atomic_path(args.out) as tmp:
            table.to_csv(tmp)
    return 0


def _run_options(args) -> dict:
    """The run options (device, batch size, ...) given on the command line, by name."""
    from ..embed_config import RUN_FIELDS

    return {name: getattr(args, name) for name in RUN_FIELDS if getattr(args, name, None) is not None}


def _run_score(args) -> int:
    from ..score import score

    options = _dataset_options(args, needs_dataset=False)
    table = score(args.bank, args.source, args.out, k=args.k, novelty_quantile=args.novelty_quantile, eta=args.eta, gamma=args.gamma,
                  progress=not args.quiet, dataset_options=options, model=args.model, **_run_options(args))
    if not args.quiet:
        q = np.quantile(table["likelihood"], [0.0, 0.5, 1.0])
        print(f"scored {len(table)} images: {int(table['novel'].sum())} novel (nearest training distance > "
              f"{table.attrs['novelty_threshold']:.4g}); likelihood min {q[0]:.3f} median {q[1]:.3f} max {q[2]:.3f}; wrote {args.out}")
    return 0


def _run_quality(args) -> int:
    from ..bank import LikelihoodBank
    from ..quality import knn_agreement
    from ..score import bank_embeddings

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
    from ..bank import LikelihoodBank
    from ..report import write_report

    from ..bank import resolve_bank_folder

    bank = LikelihoodBank.load(args.bank)
    folder = resolve_bank_folder(args.bank)
    out = write_report(bank, args.out or folder / "report.html", folder=folder, **_report_options(args))
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)")
    return 0


def _run_figures(args) -> int:
    from ..bank import LikelihoodBank
    from ..report import write_figures

    from ..bank import resolve_bank_folder

    folder = resolve_bank_folder(args.bank)
    files = write_figures(LikelihoodBank.load(args.bank), args.out, folder=folder, eta=args.eta, gamma=args.gamma)
    print(f"wrote {len(files)} figures to {args.out}")
    return 0


def _run_sample(args) -> int:
    from ..demo import make_sample_folder

    dest = make_sample_folder(args.dest, seed=args.seed)
    count = sum(1 for _ in dest.rglob("*.jpg"))
    print(f"wrote {count} photos to {dest} (day/, flower/, and the rare night/)")
    return 0


def _run_evaluate(args) -> int:
    from .._io import atomic_path
    from ..evaluation import evaluate

    table = evaluate(args.likelihoods, args.predictions, compare=args.compare, metric=args.metric, by=args.by, bins=args.bins,
                     tail=args.tail, bootstrap=args.bootstrap, seed=args.seed, ground_truth=args.ground_truth)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.out) as tmp:
        if args.out.suffix.lower() == ".json":
            table.to_json(tmp, orient="records", indent=1)
        else:
            table.to_csv(tmp, index=False)
    if args.ground_truth is not None:
        shown = ["slice", "n", "boxes", "value", "ap50"] + (["compare", "difference"] if args.compare is not None else [])
    else:
        shown = ["slice", "n", "value", "ci_low", "ci_high"] + (["compare", "difference", "difference_ci_low", "difference_ci_high"]
                                                                 if args.compare is not None else [])
    print(table[shown].to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    unmatched = table.attrs["without_results"]
    print(f"mean {table.attrs['metric']} per slice written to {args.out}" +
          (f"; {unmatched} sample(s) of the likelihoods have no result (not evaluated)" if unmatched else ""))
    return 0


def _run_select(args) -> int:
    from .._io import atomic_path
    from ..selection import select

    picks = select(args.bank, args.pool, args.budget, radius=args.radius, per_class=args.per_class, k=args.k,
                   novelty_quantile=args.novelty_quantile,
                   progress=not args.quiet, dataset_options=_dataset_options(args, needs_dataset=False), **_run_options(args))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.out) as tmp:
        if args.out.suffix.lower() == ".json":
            picks.replace({np.inf: None}).to_json(tmp, orient="records", indent=1)
        else:
            picks.to_csv(tmp, index=False)
    if args.gallery is not None:
        from ..report import write_selection_gallery

        write_selection_gallery(picks, args.gallery, pool_root=args.pool, bank=args.bank)
    if not args.quiet:
        rare = int((picks["likelihood"] < TAIL_BELOW).sum())
        print(f"picked {len(picks)} of {picks.attrs['pool_size']} pool images ({rare} in rare regions, L < {TAIL_BELOW:g}; "
              f"{int(picks['novel'].sum())} novel); radius {picks.attrs['radius']:.4g}; wrote {args.out}" +
              (f" and {args.gallery}" if args.gallery is not None else ""))
    return 0


COMMANDS = {
    "analyze": _run_analyze, "embed": _run_embed, "cluster": _run_cluster, "weights": _run_weights,
    "export": _run_export, "import-pkl": _run_import, "explain": _run_explain, "report": _run_report,
    "score": _run_score, "quality": _run_quality, "evaluate": _run_evaluate, "select": _run_select, "figures": _run_figures, "sample": _run_sample,
}
