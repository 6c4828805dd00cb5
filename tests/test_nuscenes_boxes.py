"""nuScenes object boxes as nuscenes-devkit computes them: its own ``export_2d_annotations_as_json``
function, run on the same tables, is the referee (boxes cut by every edge of the image, boxes
partly behind the camera, annotations that cannot be placed)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from fakes import calibrate_nuscenes, make_nuscenes, nuscenes_annotation, write_nuscenes_tables

from datasetequity.pipeline import analyze
from datasetequity.sources.nuscenes import clip_to_rectangle, convex_hull

PCA = {"projection": "pca", "progress": False}
CAMERAS = ["CAM_FRONT", "CAM_BACK"]


@pytest.fixture(scope="module")
def boxed(tmp_path_factory, photos):
    """Random boxes around the ego of samples 0-5 (in front, behind, cut by the image's edges,
    straddling the camera plane), and on sample 6 one box with only 2 corners in front of the
    front camera; plus annotations of an unknown sample, a NaN translation and a zero size."""
    ns = make_nuscenes(tmp_path_factory.mktemp("ns_boxes"), photos)
    tables, ego = calibrate_nuscenes(ns)
    rng = np.random.default_rng(7)
    instances = [{"token": "i" * 32, "category_token": "c" * 32, "nbr_annotations": 1}]
    annotations = []
    for s_index, sample in enumerate(tables["sample"][:6]):
        ex, ey, _ = ego[sample["token"]]
        for k in range(30):
            ahead, left, up = rng.uniform(-25, 30), rng.uniform(-20, 20), rng.uniform(-2, 6)
            size = (rng.uniform(0.5, 3), rng.uniform(0.5, 6), rng.uniform(0.5, 3))
            # ego x (ahead) is global +y, ego y (left) is global -x
            annotations.append(nuscenes_annotation(f"{s_index:02d}{k:030x}", sample["token"], "i" * 32,
                                                   [ex - left, ey + ahead, up], size, yaw=rng.uniform(-np.pi, np.pi)))
    ex, ey, _ = ego[tables["sample"][6]["token"]]
    # A 2 m cube turned 45 degrees whose centre is 0.8 m behind the front camera: only its front
    # vertical edge (2 corners, 0.6 m ahead) is in front of the camera, a vertical line in the image.
    behind = nuscenes_annotation("d" * 32, tables["sample"][6]["token"], "i" * 32, [ex, ey - 0.8, 1.5], (2.0, 2.0, 1.5), yaw=np.pi / 4)
    annotations.append(behind)
    # The devkit's referee copy of the tables: it cannot load the annotations below (it raises).
    import shutil

    shutil.copytree(ns / "v1.0-mini", ns / "v1.0-referee")
    write_nuscenes_tables(ns, {"instance": instances, "sample_annotation": annotations}, "v1.0-referee")
    annotations.append(nuscenes_annotation("e" * 32, "f" * 32, "i" * 32, [ex, ey + 10, 1.5]))  # no such sample
    annotations.append({**nuscenes_annotation("n" * 32, tables["sample"][7]["token"], "i" * 32, [ex, ey + 10, 1.5]),
                        "translation": [float("nan"), ey + 10, 1.5]})
    annotations.append(nuscenes_annotation("z" * 32, tables["sample"][7]["token"], "i" * 32, [ex, ey + 10, 1.5], (0.0, 4.0, 1.5)))
    write_nuscenes_tables(ns, {"instance": instances, "sample_annotation": annotations})
    out = tmp_path_factory.mktemp("ns_boxes_run") / "run"
    result = analyze(ns, out, dataset_options={"dataset": "nuscenes", "version": "v1.0-mini", "split": "all",
                                               "cameras": CAMERAS, "unit": "object"}, **PCA)
    errors = pd.read_csv(out / "errors.csv", dtype=str, keep_default_na=False)
    return ns, tables, result.bank.to_pandas().set_index("sample_id"), errors


def _devkit_boxes(ns, tables):
    """The devkit's 2-D boxes of every camera key frame, by ``<annotation>:<camera>``; the key
    frames it raises on, by sample token."""
    export = pytest.importorskip("nuscenes.scripts.export_2d_annotations_as_json",
                                 reason="the referee is nuscenes-devkit: pip install --no-deps nuscenes-devkit")
    from nuscenes.nuscenes import NuScenes

    export.nusc = NuScenes(version="v1.0-referee", dataroot=str(ns), verbose=False)
    boxes, raised = {}, {}
    for record in export.nusc.sample_data:
        if not record["is_key_frame"] or record["channel"] not in CAMERAS:
            continue
        try:
            found = export.get_2d_boxes(record["token"], ["", "1", "2", "3", "4"])
        except Exception as error:  # the devkit's own failure on a box of two corners
            raised[record["sample_token"]] = error
            continue
        for entry in found:
            boxes[f"{entry['sample_annotation_token']}:{record['channel']}"] = entry["bbox_corners"]
    return boxes, raised


def test_boxes_equal_the_devkits_own_export_also_where_the_image_cuts_them(boxed):
    ns, tables, bank, errors = boxed
    theirs, raised = _devkit_boxes(ns, tables)
    # Sample 6's lone box has two corners in front of the camera: the devkit raises on it.
    assert set(raised) == {tables["sample"][6]["token"]}
    # Beside the devkit's boxes we have only the ones whose crop is below --min-box-size (8 px).
    small = errors[errors["reason"].str.contains("under the minimum size")]["sample_id"]
    assert set(bank.index) | set(small) == set(theirs), (sorted(set(theirs) - set(bank.index) - set(small))[:5])
    mine = bank[["x1", "y1", "x2", "y2"]].astype(float)
    difference = np.abs(mine.to_numpy() - np.array([theirs[i] for i in mine.index]))
    assert difference.max() < 0.01  # the bank keeps 3 decimals
    # The fixture cuts boxes at every edge of the 1600 x 900 image, and the devkit agrees on those.
    for column, edge in (("x1", 0.0), ("y1", 0.0), ("x2", 1600.0), ("y2", 900.0)):
        assert (mine[column] == edge).sum() >= 3, column
    assert ((mine["x1"] == 0) | (mine["y1"] == 0) | (mine["x2"] == 1600) | (mine["y2"] == 900)).sum() >= 20


def test_a_box_with_two_corners_in_front_is_recorded_not_boxed(boxed):
    ns, tables, bank, errors = boxed
    row = errors.set_index("sample_id").loc["d" * 32 + ":CAM_FRONT"]
    assert "only 2 of its 8 corners are in front of the camera" in row["reason"] and row["stage"] == "objects"
    # The back camera sees the rest of it, and boxes it as the devkit does (the test above).
    assert "d" * 32 + ":CAM_FRONT" not in bank.index and "d" * 32 + ":CAM_BACK" in bank.index


def test_annotations_that_cannot_be_placed_are_recorded_with_their_reason(boxed):
    ns, tables, bank, errors = boxed
    reasons = errors.set_index("sample_id")["reason"]
    assert "names sample token 'ffffffffffffffffffffffffffffffff', which is not in" in reasons["e" * 32]
    assert "translation that is not 3 finite numbers" in reasons["n" * 32]
    assert "size (width, length, height) that is not > 0" in reasons["z" * 32]
    for token in ("e", "n", "z"):
        assert "in view of none" not in reasons[token * 32]


def test_the_hull_clip_equals_shapely_on_random_polygons():
    shapely = pytest.importorskip("shapely.geometry", reason="shapely (a dev extra) is the reference here")
    rng = np.random.default_rng(0)
    canvas = shapely.box(0, 0, 1600, 900)
    for _ in range(300):
        points = rng.uniform(-800, 2400, size=(rng.integers(3, 9), 2))
        hull = shapely.MultiPoint([tuple(p) for p in points]).convex_hull
        mine = clip_to_rectangle(convex_hull(points), 1600.0, 900.0)
        if not hull.intersects(canvas) or hull.intersection(canvas).area == 0:
            assert len(mine) == 0 or np.ptp(mine[:, 0]) * np.ptp(mine[:, 1]) == 0
            continue
        np.testing.assert_allclose([*mine.min(axis=0), *mine.max(axis=0)], hull.intersection(canvas).bounds, atol=1e-6)
