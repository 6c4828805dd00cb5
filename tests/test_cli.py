import json
import re
import subprocess
import sys

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from datasetequity import LikelihoodBank, generalized_focal_weight
from datasetequity.cli import build_parser, main


def test_analyze_end_to_end_on_real_photos(sample_folder, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["analyze", str(sample_folder), "--out", str(out), "--quiet"]) == 0
    assert capsys.readouterr().out == ""
    assert main(["analyze", str(sample_folder), "--out", str(out), "--seed", "0"]) == 0
    printed = capsys.readouterr().out
    for field in ("samples            45", "embedded           0 new, 45 reused", "clusters", "noise fraction",
                  "eps ", "likelihood         calibrated: min", "rarest samples     night/", "rarest clusters",
                  "time per stage", "bank"):
        assert field in printed
    bank = LikelihoodBank.load(out)
    assert len(bank) == 45
    config = (out / "config.toml").read_text()
    assert 'projection = "tsne3d"' in config and "seed = 0" in config


def test_verbose_logs_stages_choices_and_skipped_inputs_and_the_api_stays_silent(sample_folder, tmp_path, capfd, caplog):
    import logging
    import shutil

    from datasetequity import DatasetEquity

    folder = tmp_path / "flowers"
    shutil.copytree(sample_folder / "flower", folder)
    (folder / "broken.jpg").write_bytes(b"not a jpeg")
    assert main(["analyze", str(folder), "--out", str(tmp_path / "run"), "--quiet"]) == 0
    assert "datasetequity: fit" not in capfd.readouterr().err  # silent without -v
    assert main(["analyze", str(folder), "--out", str(tmp_path / "run"), "-v"]) == 0
    logged = capfd.readouterr().err
    for line in ("datasetequity: fit: 12 samples x 1280 features; likelihood calibrated",
                 "datasetequity: chosen: tsne_max_samples 1000, tsne_theta 0.8 (t-SNE only draws the picture)",
                 "datasetequity: skipped broken.jpg (decode)", "datasetequity: embedded 0 image(s)", "datasetequity: projected (tsne3d)",
                 "datasetequity: clustered with dbscan (eps ", "datasetequity: bank of 12 samples written to"):
        assert line in logged, (line, logged)
    # The API says nothing unless the caller asks for the log.
    X = np.random.default_rng(0).normal(size=(60, 8))
    capfd.readouterr()
    DatasetEquity(projection="pca").fit(X)
    assert "fit:" not in capfd.readouterr().err
    with caplog.at_level(logging.INFO, logger="datasetequity"):
        DatasetEquity(projection="pca").fit(X)
    assert any(r.name == "datasetequity.pipeline.estimator" and r.getMessage().startswith("fit: 60 samples x 8 features") for r in caplog.records)


@pytest.mark.subprocess
def test_console_script_runs(sample_folder, tmp_path):
    """The installed entry point, in a subprocess, as a user would call it."""
    result = subprocess.run(
        [sys.executable, "-m", "datasetequity.cli", "analyze", str(sample_folder / "flower"), "--out", str(tmp_path / "r"),
         "--projection", "pca", "--cluster", "hdbscan", "--noise-policy", "group", "--quiet"],
        capture_output=True, text=True, timeout=300,
    )
    assert result.returncode == 0, result.stderr
    meta = json.loads((tmp_path / "r" / "bank.json").read_text())
    assert meta["parameters"]["projection"] == "pca" and meta["parameters"]["cluster"] == "hdbscan"
    assert meta["parameters"]["noise_policy"] == "group"


def test_config_file_sets_flags_and_command_line_wins(sample_folder, tmp_path):
    config = tmp_path / "equity.toml"
    config.write_text('[datasetequity]\nprojection = "tsne2d"\neps = 3.0\nmin-samples = 3\nseed = 4\n')
    out = tmp_path / "run"
    assert main(["analyze", str(sample_folder), "--out", str(out), "--config", str(config), "--seed", "9", "--quiet"]) == 0
    params = LikelihoodBank.load(out).meta["parameters"]
    assert params["projection"] == "tsne2d" and params["eps"] == 3.0 and params["min_samples"] == 3
    assert params["seed"] == 9
    assert LikelihoodBank.load(out).to_pandas()["z"].isna().all()
    resolved = (out / "config.toml").read_text()
    assert "eps = 3.0" in resolved and "seed = 9" in resolved
    bad = tmp_path / "bad.toml"
    bad.write_text("epsilon = 2\n")
    with pytest.raises(SystemExit, match="unknown key 'epsilon'"):
        main(["analyze", str(sample_folder), "--out", str(out), "--config", str(bad)])


def test_cluster_precomputed_parquet_and_npy(tmp_path, capsys):
    from sklearn.datasets import make_blobs

    X, _ = make_blobs([80, 30, 6], n_features=16, random_state=0)
    ids = [f"frame_{i:04d}" for i in range(len(X))]
    values = pa.array(X.astype(np.float32).ravel())
    pq.write_table(pa.table({"sample_id": ids, "embedding": pa.ListArray.from_arrays(np.arange(0, X.size + 1, 16, dtype=np.int32), values)}),
                   tmp_path / "emb.parquet")
    assert main(["cluster", str(tmp_path / "emb.parquet"), "--out", str(tmp_path / "a"), "--seed", "1"]) == 0
    assert "samples            116" in capsys.readouterr().out
    np.save(tmp_path / "emb.npy", X.astype(np.float32))  # the values the Parquet file holds
    (tmp_path / "ids.txt").write_text("\n".join(ids) + "\n")
    assert main(["cluster", str(tmp_path / "emb.npy"), "--ids", str(tmp_path / "ids.txt"), "--out", str(tmp_path / "b"), "--seed", "1", "--quiet"]) == 0
    a, b = LikelihoodBank.load(tmp_path / "a").to_pandas(), LikelihoodBank.load(tmp_path / "b").to_pandas()
    assert a["sample_id"].tolist() == ids
    np.testing.assert_allclose(a["likelihood"], b["likelihood"])


def test_embed_then_cluster_from_the_store(sample_folder, tmp_path):
    out = tmp_path / "emb"
    export = tmp_path / "embeddings.parquet"
    assert main(["embed", str(sample_folder), "--out", str(out), "--export", str(export), "--quiet"]) == 0
    table = pq.read_table(export)
    assert table.num_rows == 45 and table.schema.field("embedding").type.list_size == 1280
    assert main(["cluster", str(out), "--out", str(tmp_path / "bank"), "--quiet"]) == 0
    bank = LikelihoodBank.load(tmp_path / "bank")
    assert len(bank) == 45 and bank.meta["model"]["model"] == "efficientnet-lite0"
    assert bank.to_pandas()["path"].iloc[0].endswith(".jpg")


def test_weights_command(analyzed, tmp_path, capsys):
    out = tmp_path / "w.csv"
    assert main(["weights", str(analyzed.out), "--eta", "0.5", "--gamma", "2", "--out", str(out)]) == 0
    table = pd.read_csv(out)
    assert list(table.columns) == ["sample_id", "likelihood", "weight"] and len(table) == 45
    np.testing.assert_allclose(table["weight"], generalized_focal_weight(table["likelihood"].to_numpy(), eta=0.5, gamma=2))
    assert "wrote 45 weights" in capsys.readouterr().out
    assert main(["weights", str(analyzed.out), "--out", str(tmp_path / "w.parquet")]) == 0
    assert len(pd.read_parquet(tmp_path / "w.parquet")) == 45


def test_weights_tail_share_chooses_one_eta_for_the_set(tmp_path, capsys):
    from datasetequity.weights import tail_share

    likelihood = np.r_[np.full(4, 0.2), np.linspace(0.8, 1.0, 196)]
    LikelihoodBank.from_arrays([f"s{i}" for i in range(200)], likelihood=likelihood).save(tmp_path / "bank")
    out = tmp_path / "w.csv"
    assert main(["weights", str(tmp_path / "bank"), "--tail-share", "0.25", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    eta = float(re.search(r"pass --eta (\S+) to score", printed).group(1))
    assert 0.01 <= eta < 0.1 and "4 samples have L < 0.5; they hold 25.0% of the total weight" in printed
    table = pd.read_csv(out)
    np.testing.assert_allclose(table["weight"], generalized_focal_weight(likelihood, eta=eta, gamma=8), rtol=1e-5)
    assert tail_share(likelihood, eta=eta) == pytest.approx(0.25, abs=1e-5)
    # without --tail-share the shipped curve, and the tail's share is said
    assert main(["weights", str(tmp_path / "bank"), "--out", str(out)]) == 0
    shipped = tail_share(likelihood, eta=0.1)
    assert f"they hold {shipped:.1%} of the total weight" in capsys.readouterr().out and shipped < 0.25
    assert main(["weights", str(tmp_path / "bank"), "--tail-share", "1.5", "--out", str(out)]) == 2
    assert "share must be in (0, 1), got 1.5" in capsys.readouterr().err


def test_sample_command(tmp_path, capsys):
    assert main(["sample", str(tmp_path / "s")]) == 0
    assert "wrote 45 photos" in capsys.readouterr().out
    assert len(list((tmp_path / "s" / "night").glob("*.jpg"))) == 3


def test_errors_are_one_clear_line(tmp_path, capsys):
    assert main(["analyze", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]) == 2
    assert "datasetequity: error: source" in capsys.readouterr().err
    assert main(["weights", str(tmp_path), "--out", str(tmp_path / "w.csv")]) == 2
    assert "no likelihood bank" in capsys.readouterr().err
    np.save(tmp_path / "bad.npy", np.array([[1.0, np.nan], [0.0, 1.0]]))
    assert main(["cluster", str(tmp_path / "bad.npy"), "--out", str(tmp_path / "o")]) == 2
    assert "must be finite" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["analyze", str(tmp_path), "--out", str(tmp_path), "--noise-policy", "drop"])


def test_help_documents_every_flag():
    parser = build_parser()
    from datasetequity.cli.config import subparser

    for command in ("analyze", "embed", "cluster", "weights", "sample"):
        sub = subparser(parser, command)
        for action in sub.options.values():
            if action.option_strings and action.dest != "help":
                assert action.help, f"{command} {action.option_strings} has no help"
        text = sub.format_help()
        if command == "analyze":
            for flag in ("--seed", "--eps", "--min-samples", "--projection", "--cluster", "--noise-policy", "--batch-size",
                         "--device", "--config", "--workers"):
                assert flag in text


def test_cluster_with_landmarks_and_hdbscan_backend_flags(tmp_path):
    from sklearn.datasets import make_blobs

    X, _ = make_blobs([80, 30, 10], n_features=16, random_state=0)
    np.save(tmp_path / "emb.npy", X)
    assert main(["cluster", str(tmp_path / "emb.npy"), "--out", str(tmp_path / "b"), "--tsne-max-samples", "60",
                 "--cluster", "hdbscan", "--hdbscan-backend", "sklearn", "--quiet"]) == 0
    params = LikelihoodBank.load(tmp_path / "b").meta["parameters"]
    assert params["tsne_landmarks"] == 60 and params["tsne_max_samples"] == 60
    assert params["hdbscan_implementation"] == "sklearn"


def test_embedding_flags_come_from_embed_config():
    from dataclasses import fields

    from datasetequity.embed_config import EMBED_OPTIONS, EmbedConfig

    parser = build_parser()
    analyze = parser.commands["analyze"]
    assert [o.name for o in EMBED_OPTIONS] == [f.name for f in fields(EmbedConfig)]
    for option in EMBED_OPTIONS:
        assert analyze.declared[option.name] is option, option.name
        assert option.help.split("{models}")[-1][-20:].replace("%", "%%") in analyze.options[option.name].help, option.name


def undeclared_flags(parser) -> list[str]:
    """Every command's flags that no datasetequity.options.Option added (-h and --version aside)."""
    return [f"{name} {action.option_strings}" for name, command in parser.commands.items()
            for dest, action in command.options.items()
            if action.option_strings and dest != "help" and command.declared.get(dest) is None]


def test_every_flag_of_every_command_is_declared_by_an_option(tmp_path):
    """One way to declare an option: a flag added to the parser by hand fails this test."""
    parser = build_parser()
    assert undeclared_flags(parser) == []
    declared = sum(len(command.declared) for command in parser.commands.values())
    assert declared > 150  # every command's flags: measured 239 over 14 commands
    parser.commands["score"].add_argument("--by-hand", default=None, help="added outside the mechanism")
    assert undeclared_flags(parser) == ["score ['--by-hand']"]
    # Each option's help says its default, as --help shows it, and the reference lists every table.
    from datasetequity.cli.reference import SECTIONS, options_markdown

    text = options_markdown()
    for _, _, options, _ in SECTIONS:
        for option in options:
            assert f"| `{option.name}` | `{option.cli_flag}`" in text, option.name


def test_bad_options_are_refused_before_any_image_is_read(sample_folder, tmp_path, capsys):
    out = tmp_path / "run"
    cases = [
        (["--eps", "-1"], "eps must be a finite number > 0"),
        (["--min-samples", "0"], "min_samples must be an integer >= 1"),
        (["--perplexity", "0"], "perplexity must be a finite number > 0"),
        (["--eps-quantile", "5"], "eps_quantile must be a number in (0, 1]"),
        (["--image-size", "100000"], "image_size must be an integer in [8, 4096]"),
        (["--device", "bogus"], "device must be cpu, cuda, cuda:N or mps"),
        (["--device", "cuda"], "sees no CUDA device; use --device cpu"),
        (["--preset", "authors"], "preset applies to resnet101 only"),
        (["--ray-actors", "2"], "need(s) engine 'ray'"),
        (["--checkpoint", str(tmp_path / "none.pth")], "none.pth' does not exist"),
    ]
    for flags, message in cases:
        assert main(["analyze", str(sample_folder), "--out", str(out), "--quiet", *flags]) == 2, flags
        assert message in capsys.readouterr().err, flags
        assert not (out / "store").exists(), flags  # nothing was embedded first
    config = tmp_path / "bad.toml"
    for text, message in [("batch-size = 8.5\n", "batch_size must be an integer"), ('draft = "false"\n', "draft must be true or false"),
                          ("model = 5\n", "model must be a non-empty string"), ("seed = 1.5\n", "seed must be an integer")]:
        config.write_text(text)
        try:
            rc = main(["analyze", str(sample_folder), "--out", str(out), "--quiet", "--config", str(config)])
            printed = capsys.readouterr().err
        except SystemExit as exit_:  # caught while reading the file: argparse's way out, with the message
            rc, printed = 2, str(exit_)
        assert rc == 2 and message in printed, (text, printed)
    from datasetequity import analyze

    with pytest.raises(TypeError, match=r"unknown option\(s\) \['bogus'\]"):
        analyze(sample_folder, out, bogus=1)
    assert not (out / "store").exists()


def test_old_names_still_work_with_a_warning(sample_folder, tmp_path, capsys):
    from datasetequity.embedding.efficientnet_lite import efficientnet_lite0_weights

    night = str(sample_folder / "night")
    assert main(["analyze", night, "--out", str(tmp_path / "a"), "--quiet", "--projection", "pca",
                 "--weights", str(efficientnet_lite0_weights())]) == 0
    assert "--weights is now --checkpoint" in capsys.readouterr().err
    assert 'checkpoint = "' in (tmp_path / "a" / "config.toml").read_text()
    from datasetequity import analyze

    with pytest.warns(DeprecationWarning, match="'weights' is now 'checkpoint'"):
        analyze(night, tmp_path / "b", progress=False, projection="pca", weights=efficientnet_lite0_weights())


def _blob_embeddings(tmp_path) -> str:
    """Three blobs of 80, 30 and 6 points in 16-d, saved as an embeddings file."""
    from sklearn.datasets import make_blobs

    X, _ = make_blobs([80, 30, 6], n_features=16, random_state=0)
    np.save(tmp_path / "emb.npy", X.astype(np.float32))
    return str(tmp_path / "emb.npy")


def test_tsne_theta_flag_and_config_key_reach_the_bank(tmp_path, capsys):
    emb = _blob_embeddings(tmp_path)
    assert main(["cluster", emb, "--out", str(tmp_path / "auto"), "--quiet"]) == 0
    assert main(["cluster", emb, "--out", str(tmp_path / "flag"), "--tsne-theta", "0.6", "--quiet"]) == 0
    (tmp_path / "t.toml").write_text("tsne_theta = 0.7\n")
    assert main(["cluster", emb, "--out", str(tmp_path / "key"), "--config", str(tmp_path / "t.toml"), "--quiet"]) == 0
    for name, expected in (("auto", 0.8), ("flag", 0.6), ("key", 0.7)):
        assert LikelihoodBank.load(tmp_path / name).meta["parameters"]["tsne_theta"] == expected, name
    with pytest.raises(SystemExit):
        main(["cluster", emb, "--out", str(tmp_path / "bad"), "--tsne-theta", "fine"])
    assert "--tsne-theta: expected 'auto' or a number in (0, 1]" in capsys.readouterr().err
    assert main(["cluster", emb, "--out", str(tmp_path / "bad"), "--tsne-theta", "2"]) != 0
    assert "tsne_theta must be 'auto' or a number in (0, 1], got 2.0" in capsys.readouterr().err
    assert not (tmp_path / "bad" / "bank.parquet").exists()


def test_defaults_paper_is_the_papers_pipeline_and_explicit_options_win(tmp_path):
    from datasetequity.weights import generalized_focal_weight

    emb = _blob_embeddings(tmp_path)
    assert main(["cluster", emb, "--out", str(tmp_path / "tuned"), "--quiet"]) == 0
    assert main(["cluster", emb, "--out", str(tmp_path / "paper"), "--defaults", "paper", "--quiet"]) == 0
    (tmp_path / "c.toml").write_text('defaults = "paper"\nnoise_policy = "nearest"\n')
    assert main(["cluster", emb, "--out", str(tmp_path / "mixed"), "--config", str(tmp_path / "c.toml"),
                 "--likelihood", "density", "--quiet"]) == 0
    params = {name: LikelihoodBank.load(tmp_path / name).meta["parameters"] for name in ("tuned", "paper", "mixed")}
    assert (params["tuned"]["likelihood"], params["tuned"]["cluster"], params["tuned"]["noise_policy"]) == ("calibrated", "auto", "singleton")
    assert (params["paper"]["likelihood"], params["paper"]["cluster"], params["paper"]["noise_policy"]) == ("cluster", "dbscan", "group")
    assert params["tuned"]["normalize_embeddings"] is True and params["paper"]["normalize_embeddings"] is False
    assert params["mixed"]["normalize_embeddings"] is False  # the preset's, kept under the config's other keys
    # The config's key beats the preset, the flag beats both; the preset's other settings stay.
    assert (params["mixed"]["likelihood"], params["mixed"]["cluster"], params["mixed"]["noise_policy"]) == ("density", "dbscan", "nearest")
    # the flag beats the preset, and the config key beats the preset, for normalisation too
    assert main(["cluster", emb, "--out", str(tmp_path / "flag"), "--defaults", "paper", "--normalize-embeddings", "--quiet"]) == 0
    (tmp_path / "n.toml").write_text('defaults = "paper"\nnormalize_embeddings = true\n')
    assert main(["cluster", emb, "--out", str(tmp_path / "key"), "--config", str(tmp_path / "n.toml"), "--quiet"]) == 0
    assert main(["cluster", emb, "--out", str(tmp_path / "off"), "--no-normalize-embeddings", "--quiet"]) == 0
    for name, expected in (("flag", True), ("key", True), ("off", False)):
        assert LikelihoodBank.load(tmp_path / name).meta["parameters"]["normalize_embeddings"] is expected, name
    paper = LikelihoodBank.load(tmp_path / "paper").to_pandas()
    assert (paper["likelihood"] == paper["cluster_size"] / paper["largest_cluster_size"]).all()
    # weights: the tuned eta 0.1, gamma 8 by default, the paper's 1 and 5 with --defaults paper
    for flags, (eta, gamma) in (([], (0.1, 8.0)), (["--defaults", "paper"], (1.0, 5.0)), (["--defaults", "paper", "--eta", "0.3"], (0.3, 5.0))):
        out = tmp_path / f"w{len(flags)}.csv"
        assert main(["weights", str(tmp_path / "paper"), "--out", str(out), *flags]) == 0
        table = pd.read_csv(out)
        np.testing.assert_allclose(table["weight"], generalized_focal_weight(table["likelihood"].to_numpy(), eta, gamma))
