"""Objects as samples (--unit object): one row per annotated box on every layout with boxes,
counted against the annotation files read by their own readers, ids that say where the
object is, crops that are the box's pixels, and likelihoods among each class's objects."""

from __future__ import annotations

import json
import pickle
import shutil

import numpy as np
import pandas as pd
import pytest
from fakes import add_waymo_camera_boxes, calibrate_nuscenes, make_bdd100k, make_kitti, make_nuscenes, make_waymo, nuscenes_annotation, write_nuscenes_tables
from PIL import Image

from datasetequity.cli import main
from datasetequity.pipeline import analyze

PCA = {"projection": "pca", "progress": False}


def _errors(run) -> pd.DataFrame:
    return pd.read_csv(run / "errors.csv", dtype=str, keep_default_na=False)


def _kitti_lines(rng, count):
    """KITTI label lines of ``count`` boxes of 40-120 px, Cars and Cyclists alternating."""
    lines = []
    for k in range(count):
        x1, y1 = rng.uniform(0, 1000), rng.uniform(0, 250)
        w, h = rng.uniform(40, 120), rng.uniform(40, 100)
        kind = "Car" if k % 3 else "Cyclist"
        lines.append(f"{kind} {rng.uniform(0, 0.5):.2f} {k % 3} -1.58 {x1:.2f} {y1:.2f} {x1 + w:.2f} {y1 + h:.2f} "
                     "1.65 1.67 3.64 -0.65 1.71 46.70 -1.59")
    return lines


@pytest.fixture(scope="module")
def kitti(tmp_path_factory, photos):
    root = tmp_path_factory.mktemp("kitti_objects")
    kitti = make_kitti(root, photos)
    rng = np.random.default_rng(4)
    for frame in ("000000", "000002", "000004", "000005"):
        lines = _kitti_lines(rng, 9)
        lines.insert(3, "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10")
        if frame == "000002":
            lines.append("Pedestrian 0.00 0 0.21 423.17 173.67 426.17 224.03 1.60 0.38 0.30 -5.87 1.63 23.11 -0.03")  # 3 px wide
            lines.append("Car 0.00 0 this is not a label line")
            lines.append("")
        (kitti / "training" / "label_2" / f"{frame}.txt").write_text("\n".join(lines) + "\n")
    return kitti


@pytest.fixture(scope="module")
def kitti_run(kitti, tmp_path_factory):
    out = tmp_path_factory.mktemp("kitti_object_run") / "run"
    result = analyze(kitti, out, dataset_options={"dataset": "kitti", "unit": "object"}, **PCA)
    return out, result


def test_kitti_objects_one_row_per_box_counted_against_label_2(kitti, kitti_run):
    out, result = kitti_run
    bank = result.bank.to_pandas()
    expected, refused = [], []
    for frame in ("000000", "000002", "000004", "000005"):
        for line_number, line in enumerate((kitti / "training" / "label_2" / f"{frame}.txt").read_text().splitlines()):
            fields = line.split()
            if not fields or fields[0] == "DontCare":
                continue
            usable = len(fields) == 15 and float(fields[6]) - float(fields[4]) >= 8
            (expected if usable else refused).append(f"{frame}:{line_number}")
    assert sorted(bank["sample_id"]) == sorted(expected)  # the DontCare at line 3 shifts nothing: every line is counted
    errors = _errors(out)
    assert sorted(errors["sample_id"]) == sorted(refused)
    assert errors.set_index("sample_id").loc["000002:10", "reason"].startswith("box 3.0x50.4 px is under the minimum size")
    assert "not a KITTI label line" in errors.set_index("sample_id").loc["000002:11", "reason"]
    row = bank.set_index("sample_id").loc["000004:4"]
    line = (kitti / "training" / "label_2" / "000004.txt").read_text().splitlines()[4].split()
    assert (row["frame_id"], row["class"]) == ("000004", line[0])
    np.testing.assert_allclose(row[["x1", "y1", "x2", "y2"]].to_numpy(dtype=float), [float(v) for v in line[4:8]])
    assert row["truncated"] == float(line[1]) and row["occluded"] == int(line[2]) and row["frame_path"] == "training/image_2/000004.png"
    assert "n_car" not in bank.columns  # the frame's counts describe the frame, not the object


def test_a_rerun_embeds_nothing_and_a_moved_box_is_embedded_again(kitti, kitti_run, tmp_path):
    data, out = tmp_path / "KITTI3D", tmp_path / "run"
    shutil.copytree(kitti, data)
    shutil.copytree(kitti_run[0], out)
    again = analyze(data, out, dataset_options={"dataset": "kitti", "unit": "object"}, **PCA)
    assert again.embedded == 0
    label = data / "training" / "label_2" / "000005.txt"
    lines = label.read_text().splitlines()
    fields = lines[0].split()
    fields[4] = f"{float(fields[4]) + 15:.2f}"  # the box moves: its crop is another image
    label.write_text("\n".join([" ".join(fields), *lines[1:]]) + "\n")
    moved = analyze(data, out, dataset_options={"dataset": "kitti", "unit": "object"}, **PCA)
    assert moved.embedded == 1
    wider = analyze(data, out, dataset_options={"dataset": "kitti", "unit": "object", "context_margin": 0.5}, **PCA)
    assert wider.embedded == len(wider.bank)  # another margin: every crop is another image


def test_the_crop_is_the_box_with_its_margin_of_the_frame(kitti):
    from datasetequity.engines.decoding import DecodeItems
    from datasetequity.sources import create_source
    from datasetequity.sources.objects import crop_window

    source = create_source("kitti", kitti, unit="object", context_margin=0.25)
    samples = source.samples()
    sample = next(s for s in samples if s.sample_id == "000004:5")

    class Keep:  # the backend's preprocessing, here the cropped image as an array
        draft_size = None

        def __call__(self, image):
            return np.asarray(image)

    items = [(s.sample_id, (s.path, s.member), str(k)) for k, s in enumerate(samples)]
    reader = DecodeItems(items, Keep(), max_pixels=10**9)
    _, pixels, reason = reader[samples.index(sample)]
    assert reason is None
    frame = Image.open(sample.path).convert("RGB")
    x1, y1, x2, y2 = (sample.metadata[k] for k in ("x1", "y1", "x2", "y2"))
    left, top, right, bottom = crop_window((x1, y1, x2, y2), 0.25, *frame.size)
    assert left == max(0, int(np.floor(x1 - 0.25 * (x2 - x1)))) and bottom == min(frame.size[1], int(np.ceil(y2 + 0.25 * (y2 - y1))))
    np.testing.assert_array_equal(pixels, np.asarray(frame)[top:bottom, left:right])
    with pytest.raises(ValueError, match="lies outside the 100x50 image"):
        crop_window((120, 10, 150, 40), 0.1, 100, 50)


def test_class_likelihoods_are_the_estimators_own_on_each_class(kitti_run):
    from datasetequity import DatasetEquity
    from datasetequity.score import bank_embeddings

    out, result = kitti_run
    bank = result.bank.to_pandas()
    embeddings = bank_embeddings(result.bank, out)
    record = json.loads((out / "bank.json").read_text())["objects"]
    assert record["measured"] == {"Car": int((bank["class"] == "Car").sum()), "Cyclist": int((bank["class"] == "Cyclist").sum())}
    for name in record["measured"]:
        rows = (bank["class"] == name).to_numpy()
        alone = DatasetEquity(projection="pca").fit(embeddings[rows]).likelihood_
        np.testing.assert_allclose(bank.loc[rows, "likelihood_in_class"], alone)
    assert not np.allclose(bank["likelihood_in_class"], bank["likelihood"])


def test_the_frame_summary_holds_each_frames_rarest_object(kitti_run):
    out, result = kitti_run
    bank = result.bank.to_pandas()
    frames = pd.read_parquet(out / "frames.parquet").set_index("frame_id")
    assert sorted(frames.index) == sorted(bank["frame_id"].unique())
    for frame, objects in bank.groupby("frame_id"):
        rarest = objects.loc[objects["likelihood"].idxmin()]
        assert frames.loc[frame, "n_objects"] == len(objects) and frames.loc[frame, "rarest_object"] == rarest["sample_id"]
        assert frames.loc[frame, "likelihood"] == objects["likelihood"].min()
        assert frames.loc[frame, "likelihood_in_class"] == objects["likelihood_in_class"].min()
    assert "frames.parquet" in json.loads((out / "bank.json").read_text())["files"]


def test_score_reads_objects_as_the_bank_did_and_places_each_on_itself(kitti, kitti_run, tmp_path):
    from datasetequity.score import score

    run = tmp_path / "run"
    shutil.copytree(kitti_run[0], run)
    table = score(run, kitti, progress=False).set_index("sample_id")
    assert sorted(table.index) == sorted(kitti_run[1].bank.sample_ids)
    assert (table["nearest_id"] == table.index).all()
    with pytest.raises(ValueError, match="context_margin"):
        score(run, kitti, progress=False, dataset_options={"context_margin": 0.5})


def test_score_refuses_whole_frames_against_objects_and_crops_against_frames(kitti, kitti_run, analyzed, sample_folder, tmp_path):
    from datasetequity.score import score

    run = tmp_path / "run"
    shutil.copytree(kitti_run[0], run)
    with pytest.raises(ValueError, match="the bank's samples are objects, the boxes of a kitti set cropped; images read as "
                                         "folder would be whole frames"):
        score(run, sample_folder / "night", progress=False, dataset_options={"dataset": "folder"})  # was scored, in another space
    with pytest.raises(ValueError, match="scoring with --unit frame would compare whole frames"):
        score(run, kitti, progress=False, dataset_options={"unit": "frame"})
    frames = tmp_path / "frames"
    shutil.copytree(analyzed.out, frames)
    with pytest.raises(ValueError, match="the bank's samples are whole frames; scoring with --unit object would compare crops"):
        score(frames, kitti, progress=False, dataset_options={"dataset": "kitti", "unit": "object"})  # was scored


def test_coco_objects_are_the_annotations_pycocotools_reads(tmp_path, photos):
    from pycocotools.coco import COCO

    rng = np.random.default_rng(1)
    images_dir = tmp_path / "images"
    images_dir.mkdir()
    images, annotations = [], []
    for k in range(4):
        _photo(photos[k % len(photos)], (320, 240), rng).save(images_dir / f"{k:012d}.jpg", quality=90)
        images.append({"id": 500 + k, "file_name": f"{k:012d}.jpg", "width": 320, "height": 240})
        for j in range(3):
            x, y = float(rng.uniform(0, 200)), float(rng.uniform(0, 140))
            annotations.append({"id": 9000 + 10 * k + j, "image_id": 500 + k, "category_id": 1 + j % 2, "bbox": [x, y, 60.5, 45.0],
                                "area": 60.5 * 45, "iscrowd": int(j == 2)})
    annotations.append({"id": 9999, "image_id": 501, "category_id": 1, "bbox": [5, 5, 4, 4], "area": 16, "iscrowd": 0})
    data = {"images": images, "annotations": annotations,
            "categories": [{"id": 1, "name": "person"}, {"id": 2, "name": "traffic light"}]}
    annotation_file = tmp_path / "instances.json"
    annotation_file.write_text(json.dumps(data))
    out = tmp_path / "run"
    assert main(["analyze", str(images_dir), "--dataset", "coco", "--annotations", str(annotation_file), "--unit", "object",
                 "--out", str(out), "--projection", "pca", "--quiet", "--no-report"]) == 0
    coco = COCO(str(annotation_file))
    bank = pd.read_parquet(out / "bank.parquet").set_index("sample_id")
    refused = set(_errors(out)["sample_id"])
    assert set(bank.index) | refused == {str(i) for i in coco.getAnnIds()} and refused == {"9999"}
    for annotation in coco.loadAnns([int(i) for i in bank.index]):
        row = bank.loc[str(annotation["id"])]
        x, y, w, h = annotation["bbox"]
        np.testing.assert_allclose(row[["x1", "y1", "x2", "y2"]].to_numpy(dtype=float), [x, y, x + w, y + h])
        assert row["class"] == coco.loadCats(annotation["category_id"])[0]["name"]
        assert row["crowd"] == bool(annotation["iscrowd"]) and row["frame_id"] == str(annotation["image_id"])
    # The export: each annotation its own weight, each image its rarest object's; read back by pycocotools.
    exported = tmp_path / "weighted.json"
    export = ["export", str(out), "--format", "coco", "--annotations", str(annotation_file), "--out", str(exported)]
    assert main(export) == 2 and not exported.exists()  # annotation 9999 (4 px) is not in the bank: named, not guessed
    assert main([*export, "--fill-missing", "common"]) == 0
    weighted = COCO(str(exported))
    assert sorted(weighted.getAnnIds()) == sorted(coco.getAnnIds())
    from datasetequity import LikelihoodBank, generalized_focal_weight

    bank_obj = LikelihoodBank.load(out)
    for annotation in weighted.loadAnns(weighted.getAnnIds()):
        key = str(annotation["id"])
        mine = annotation["datasetequity"]
        expected = bank.loc[key, "likelihood"] if key in bank.index else 1.0
        assert mine["likelihood"] == pytest.approx(expected) and mine["weight"] == pytest.approx(float(generalized_focal_weight(expected)))
        assert key == "9999" or mine["weight_in_class"] == pytest.approx(float(bank_obj.weights([key], column="likelihood_in_class")[0]))
    for image in weighted.loadImgs(weighted.getImgIds()):
        objects = bank[bank["frame_id"] == str(image["id"])]
        assert image["datasetequity"]["likelihood"] == pytest.approx(objects["likelihood"].min())
        assert image["datasetequity"]["rarest_object"] == objects["likelihood"].idxmin()


def _photo(image, size, rng):
    h, w = image.shape[:2]
    top, left = rng.integers(0, h // 3), rng.integers(0, w // 3)
    return Image.fromarray(image[top:top + 2 * h // 3, left:left + 2 * w // 3]).resize(size)


def test_bdd100k_objects_are_the_labels_with_a_box2d(tmp_path, photos):
    bdd, frames = make_bdd100k(tmp_path, photos)
    labels_file = bdd / "labels" / "det_20" / "det_train.json"
    rows = json.loads(labels_file.read_text())
    rows[2]["labels"].append({"id": "77", "category": "lane", "poly2d": [{"vertices": [[0, 0], [5, 5]], "types": "LL"}]})
    rows[3]["labels"][0]["box2d"] = {"x1": 100.5, "y1": 50.0, "x2": 180.0, "y2": 120.25}
    rows[3]["labels"][0]["attributes"] = {"occluded": True, "truncated": False}
    rows[4]["labels"][1]["category"] = "person"  # a 2018 name: read as the toolkit's pedestrian
    labels_file.write_text(json.dumps(rows))
    out = tmp_path / "run"
    result = analyze(bdd, out, dataset_options={"dataset": "bdd100k", "unit": "object"}, **PCA)
    bank = result.bank.to_pandas().set_index("sample_id")
    every = {f"{row['name'][:-4]}:{label['id']}" for row in rows for label in row["labels"] or []}
    assert set(bank.index) | set(_errors(out)["sample_id"]) == every
    lane = f"{rows[2]['name'][:-4]}:77"
    assert lane not in bank.index and "has no box2d" in _errors(out).set_index("sample_id").loc[lane, "reason"]
    first = bank.loc[f"{rows[3]['name'][:-4]}:0"]
    assert (first["x1"], first["y2"], first["occluded"], first["truncated"]) == (100.5, 120.25, True, False)
    assert bank.loc[f"{rows[4]['name'][:-4]}:1", "class"] == "pedestrian"
    assert set(bank["timeofday"]) <= {"daytime", "night"}  # the frame's attributes come with its objects


def test_waymo_objects_are_the_camera_box_rows_of_the_chosen_cameras(tmp_path, photos):
    waymo = make_waymo(tmp_path, photos)
    expected = add_waymo_camera_boxes(waymo)
    out = tmp_path / "run"
    result = analyze(waymo, out, dataset_options={"dataset": "waymo", "unit": "object"}, **PCA)
    bank = result.bank.to_pandas().set_index("sample_id")
    assert sorted(bank.index) == sorted(expected)  # FRONT only: the SIDE_LEFT boxes are another camera's
    assert {i: bank.loc[i, "type_id"] for i in bank.index} == expected
    row = bank.iloc[0]
    assert (row["x1"], row["y1"], row["x2"], row["y2"]) == (240.0, 360.0, 360.0, 440.0)
    assert set(bank["class"]) == {"TYPE_VEHICLE", "TYPE_PEDESTRIAN"}


def test_a_waymo_segment_without_its_camera_box_file_is_recorded_not_dropped(tmp_path, photos):
    waymo = make_waymo(tmp_path, photos)
    expected = add_waymo_camera_boxes(waymo)
    lost = sorted((waymo / "training" / "camera_box").glob("*.parquet"))[0]
    lost.unlink()
    out = tmp_path / "run"
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = analyze(waymo, out, dataset_options={"dataset": "waymo", "unit": "object"}, **PCA)
    # The frames' row_group/row say where each image sits: the bank's own columns, not renamed.
    assert not [w for w in caught if "bank's own columns" in str(w.message)], [str(w.message) for w in caught]
    bank = result.bank.to_pandas()
    assert {"row_group", "row"} <= set(bank.columns) and not any(c.startswith("source_") for c in bank.columns)
    kept = {i for i in expected if not i.startswith(lost.stem)}
    assert set(result.bank.sample_ids) == kept and len(kept) < len(expected)
    row = _errors(out).set_index("sample_id").loc[lost.stem]
    assert row["stage"] == "objects" and f"no camera_box file {lost}" in row["reason"] and "3 camera image(s)" in row["reason"]
    assert not [w for w in result.bank.meta["warnings"] if "column" in w], result.bank.meta["warnings"]


def test_nuscenes_boxes_are_projected_into_the_cameras_that_see_them(tmp_path, photos):
    ns = make_nuscenes(tmp_path, photos)
    tables, ego_position = calibrate_nuscenes(ns)
    instances, annotations = [], []
    for k, sample in enumerate(tables["sample"][:4]):
        ex, ey, _ = ego_position[sample["token"]]
        instances.append({"token": f"{k:032x}", "category_token": "c" * 32, "nbr_annotations": 1})
        # 10 m ahead of the ego (global +y), 4 m long along ego x, 2 m wide: facing the front camera.
        annotations.append(nuscenes_annotation(f"a{k:031x}", sample["token"], instances[-1]["token"], [ex, ey + 10.0, 1.5]))
    first = ego_position[tables["sample"][0]["token"]]
    annotations.append({**annotations[0], "token": "b" * 32, "translation": [first[0] - 30.0, first[1], 1.5]})
    write_nuscenes_tables(ns, {"instance": instances, "sample_annotation": annotations})
    out = tmp_path / "run"
    result = analyze(ns, out, dataset_options={"dataset": "nuscenes", "version": "v1.0-mini", "split": "all",
                                               "cameras": ["CAM_FRONT", "CAM_BACK"], "unit": "object"}, **PCA)
    bank = result.bank.to_pandas().set_index("sample_id")
    assert sorted(bank.index) == sorted(f"{a['token']}:CAM_FRONT" for a in annotations[:4])
    # The box's near face is 8 m ahead, its sides 1 m left and right, its top and bottom 0.75 m
    # above and below the camera's height: x = 800 -+ 1000 * 1 / 8, y = 450 -+ 1000 * 0.75 / 8.
    row = bank.iloc[0]
    np.testing.assert_allclose(row[["x1", "y1", "x2", "y2"]].to_numpy(dtype=float), [675.0, 356.25, 925.0, 543.75], atol=1e-3)
    assert row["class"] == "vehicle.car" and row["camera"] == "CAM_FRONT" and row["frame_path"].startswith("samples/CAM_FRONT/")
    # 30 m to the ego's right (global -x) is in view of neither camera: recorded, not dropped.
    assert "in view of none of the cameras" in _errors(out).set_index("sample_id").loc["b" * 32, "reason"]
    # The bevformer export: each info of a sample with objects gets the rarest one's entry (what the
    # fork reads) and every object's beside it.
    import pickle

    infos = tmp_path / "infos.pkl"
    entries = [{"token": sample["token"], "cams": {"CAM_FRONT": {"data_path": "x.jpg"}}} for sample in tables["sample"]]
    infos.write_bytes(pickle.dumps({"infos": entries, "metadata": {"version": "v1.0-mini"}}))
    assert main(["export", str(out), "--format", "bevformer", "--infos", str(infos), "--out", str(tmp_path / "e.pkl"),
                 "--trust-pickle"]) == 0
    annotated = {i["token"]: i for i in pickle.loads((tmp_path / "e.pkl").read_bytes())["infos"] if "cluster_info" in i}
    assert sorted(annotated) == sorted(bank["frame_id"].unique())
    for token, entry in annotated.items():
        mine = bank[bank["frame_id"] == token]
        ci = entry["cluster_info"]
        assert ci["cluster_size"] / ci["largest_cluster_size"] == mine["likelihood"].min()
        assert sorted(ci["objects"]) == sorted(mine.index)


def test_object_options_are_refused_where_they_cannot_apply(sample_folder, tmp_path, capsys):
    def refused(*args):
        assert main(["analyze", *map(str, args), "--out", str(tmp_path / "run"), "--quiet"]) == 2
        return capsys.readouterr().err

    assert "the folder source has none" in refused(sample_folder, "--dataset", "folder", "--unit", "object")
    assert "--unit needs --dataset" in refused(sample_folder, "--unit", "object")
    kitti = make_kitti(tmp_path, [np.zeros((400, 600, 3), np.uint8)])
    assert "apply to objects only: add --unit object" in refused(kitti, "--dataset", "kitti", "--context-margin", "0.5")
    assert "context_margin must be" in refused(kitti, "--dataset", "kitti", "--unit", "object", "--context-margin", "-1")


def test_the_report_shows_each_classs_rarest_objects_cropped_beside_their_frames(kitti_run, tmp_path):
    import io
    import re
    import subprocess
    from html import unescape

    from datasetequity import LikelihoodBank
    from datasetequity.report._data import report_data

    out, result = kitti_run
    bank = LikelihoodBank.load(out)
    data = report_data(bank, folder=out)["objects"]
    table = bank.to_pandas()
    assert [c["class"] for c in data["classes"]] == list(table["class"].value_counts().index)
    for entry in data["classes"]:
        mine = table[table["class"] == entry["class"]].nsmallest(len(entry["objects"]), "likelihood_in_class")
        assert [o["id"] for o in entry["objects"]] == mine["sample_id"].tolist()
    first = data["classes"][0]["objects"][0]
    row = table.set_index("sample_id").loc[first["id"]]
    import base64

    crop = Image.open(io.BytesIO(base64.b64decode(first["src"].split(",", 1)[1])))
    frame = Image.open(io.BytesIO(base64.b64decode(first["frame_src"].split(",", 1)[1])))
    margin = bank.meta["source"]["context_margin"]
    width, height = (1 + 2 * margin) * (row["x2"] - row["x1"]), (1 + 2 * margin) * (row["y2"] - row["y1"])
    assert abs(crop.size[0] / crop.size[1] - width / height) < 0.1  # the crop's shape, not the frame's
    assert frame.size[0] / frame.size[1] > 3  # the whole KITTI frame (1242x375)


@pytest.mark.subprocess
def test_a_browser_draws_the_report_of_an_object_bank(kitti_run, tmp_path):
    import re
    import subprocess
    from html import unescape

    from datasetequity import LikelihoodBank
    from datasetequity.report._data import report_data

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("no chromium here to draw the report (CI installs it: .ci/run)")
    out, _ = kitti_run
    first = report_data(LikelihoodBank.load(out), folder=out, thumbnails=False)["objects"]["classes"][0]["objects"][0]
    assert main(["report", str(out), "--out", str(tmp_path / "report.html")]) == 0
    dom = subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", f"--user-data-dir={tmp_path / 'profile'}",
                          "--virtual-time-budget=5000", "--dump-dom", (tmp_path / "report.html").as_uri()],
                         capture_output=True, text=True, timeout=120)
    attrs = dict(re.findall(r'([\w-]+)="([^"]*)"', re.search(r"<body([^>]*)>", dom.stdout).group(1)))
    assert attrs.get("data-status") == "ok", attrs.get("data-error")
    assert "objects" in attrs["data-drawn"].split(",")
    assert f"frame {first['frame_id']}" in unescape(dom.stdout)


def test_bank_json_says_the_unit_and_a_frame_bank_with_frame_id_and_class_columns_is_frames(kitti_run, tmp_path):
    """A frame-level dataset whose columns happen to be called frame_id and class (a Hugging Face
    table, say) is not taken for objects: the bank says what a row is."""
    from datasetequity import LikelihoodBank
    from datasetequity.export import export_bank
    from datasetequity.pipeline import fit_bank

    out, _ = kitti_run
    objects = LikelihoodBank.load(out)
    assert json.loads((out / "bank.json").read_text())["unit"] == "object" and objects.unit == "object"
    rng = np.random.default_rng(0)
    ids = [f"img{i:03d}" for i in range(40)]
    metadata = pd.DataFrame({"frame_id": [f"clip{i // 4}" for i in range(40)], "class": rng.choice(["day", "night"], 40)})
    frames = fit_bank(ids, rng.normal(size=(40, 8)), tmp_path / "frames", metadata=metadata, projection="pca")
    assert frames.unit == "frame" and json.loads((tmp_path / "frames" / "bank.json").read_text())["unit"] == "frame"
    assert "likelihood_in_class" not in frames.to_pandas() and not (tmp_path / "frames" / "frames.parquet").exists()
    export_bank(frames, "dd3d", tmp_path / "frames.pkl")
    with open(tmp_path / "frames.pkl", "rb") as handle:
        assert sorted(pickle.load(handle)) == ids  # one entry per image, not one per "frame_id"
    # the same rows declared as objects are objects
    boxes = fit_bank(ids, rng.normal(size=(40, 8)), tmp_path / "boxes", metadata=metadata, projection="pca", unit="object")
    assert boxes.unit == "object" and "likelihood_in_class" in boxes.to_pandas()
    with pytest.raises(ValueError, match="unit='object' needs metadata with each object's frame_id and class"):
        fit_bank(ids, rng.normal(size=(40, 8)), tmp_path / "none", projection="pca", unit="object")
    # a bank of the previous release, whose bank.json had no unit, reads as it did
    old = tmp_path / "old"
    shutil.copytree(out, old)
    record = json.loads((old / "bank.json").read_text())
    del record["unit"]
    (old / "bank.json").write_text(json.dumps(record))
    assert LikelihoodBank.load(old).unit == "object"


def test_the_dd3d_export_of_an_object_bank_keeps_the_forks_frame_entry_and_adds_each_object(kitti, kitti_run, tmp_path):
    import pickle

    from datasetequity.export import pickle_globals

    out, result = kitti_run
    bank = result.bank.to_pandas().set_index("sample_id")
    target = tmp_path / "kitti_training_cluster_info.pkl"
    assert main(["export", str(out), "--format", "dd3d", "--out", str(target)]) == 0
    assert {module for module, _ in pickle_globals(target.read_bytes())} <= {"builtins"}  # plain dicts: any Python 3 reads it
    with open(target, "rb") as handle:
        info = pickle.load(handle)
    assert sorted(info) == sorted(bank["frame_id"].unique())  # keyed by frame, as the fork looks frames up
    for frame, entry in info.items():
        objects = bank[bank["frame_id"] == frame]
        # The fork's own expression reads the frame's rarest object.
        assert entry["cluster_size"] / entry["largest_cluster_size"] == objects["likelihood"].min()
        assert sorted(entry["objects"]) == sorted(objects.index)
        for object_id, mine in entry["objects"].items():
            assert mine["cluster_size"] / mine["largest_cluster_size"] == bank.loc[object_id, "likelihood"]
            assert mine["class"] == bank.loc[object_id, "class"] and mine["likelihood_in_class"] == bank.loc[object_id, "likelihood_in_class"]


def test_a_crop_travels_as_text_to_the_engines_that_ship_items_as_rows():
    from datasetequity.sources.base import Crop, ParquetImage, decode_member, encode_member

    for crop in (Crop((1.5, 2.0, 30.25, 40.0), 0.1), Crop((0.0, 0.0, 8.0, 8.0), 0.0, ParquetImage(3, 7, "[CameraImageComponent].image"))):
        assert decode_member(encode_member(crop)) == crop
        assert decode_member(encode_member(crop)).position() == crop.position()
