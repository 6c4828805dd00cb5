"""Tiny fakes of the real datasets' on-disk layouts (shared/DATASETS.md), built from real photos."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
from PIL import Image


def _crop(image: np.ndarray, size, rng, dark=False) -> Image.Image:
    h, w = image.shape[:2]
    ch, cw = int(h * 0.6), int(w * 0.6)
    top, left = rng.integers(0, h - ch), rng.integers(0, w - cw)
    crop = Image.fromarray(image[top : top + ch, left : left + cw]).resize(size, Image.BILINEAR)
    if dark:
        crop = Image.fromarray((np.asarray(crop, np.float32) * 0.25).astype(np.uint8))
    return crop


def _jpeg(image: Image.Image) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, "JPEG", quality=85)
    return buffer.getvalue()


KITTI_SPLITS = {"train": ["000000", "000002", "000004", "000005"], "val": ["000001", "000003", "000006", "000007"]}


def make_kitti(root: Path, photos, seed=0) -> Path:
    rng = np.random.default_rng(seed)
    kitti = root / "KITTI3D"
    splits = {**KITTI_SPLITS, "trainval": sorted(KITTI_SPLITS["train"] + KITTI_SPLITS["val"]), "test": ["000000", "000001", "000002"]}
    for folder in ("ImageSets", "mv3d_kitti_splits"):
        (kitti / folder).mkdir(parents=True)
        for name, ids in splits.items():
            (kitti / folder / f"{name}.txt").write_text("\n".join(ids) + "\n")
    sizes = [(1242, 375), (1241, 376), (1226, 370)]
    for part, ids in (("training", splits["trainval"]), ("testing", splits["test"])):
        for sub in ("image_2", "calib", "velodyne") + (("label_2",) if part == "training" else ()):
            (kitti / part / sub).mkdir(parents=True, exist_ok=True)
        for k, frame in enumerate(ids):
            _crop(photos[k % len(photos)], sizes[k % 3], rng).save(kitti / part / "image_2" / f"{frame}.png")
            calib = [f"P{i}: " + " ".join(["0.0"] * 12) for i in range(4)]
            calib += ["R0_rect: " + " ".join(["1.0"] * 9), "Tr_velo_to_cam: " + " ".join(["0.0"] * 12), "Tr_imu_to_velo: " + " ".join(["0.0"] * 12)]
            (kitti / part / "calib" / f"{frame}.txt").write_text("\n".join(calib) + "\n")
            rng.normal(size=(16, 4)).astype(np.float32).tofile(kitti / part / "velodyne" / f"{frame}.bin")
            if part == "training":
                lines = ["Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59"] * (k % 3 + 1)
                lines += ["Pedestrian 0.00 0 0.21 423.17 173.67 433.17 224.03 1.60 0.38 0.30 -5.87 1.63 23.11 -0.03"] * (k % 2)
                lines += ["DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10"]
                (kitti / part / "label_2" / f"{frame}.txt").write_text("\n".join(lines) + "\n")
    return kitti


NUSCENES_TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
                   "sample_annotation", "sample_data", "scene", "sensor", "visibility")


def _token(rng) -> str:
    return "".join(rng.choice(list("0123456789abcdef"), 32))


def make_nuscenes(root: Path, photos, version="v1.0-mini", seed=0) -> Path:
    """Three scenes of three key frames; CAM_FRONT and CAM_BACK; one sweep per camera."""
    rng = np.random.default_rng(seed)
    ns = root / "nuscenes"
    tables = {name: [] for name in NUSCENES_TABLES}
    sensors = {}
    for channel in ("CAM_FRONT", "CAM_BACK", "LIDAR_TOP"):
        sensor = {"token": _token(rng), "channel": channel, "modality": "lidar" if channel.startswith("LIDAR") else "camera"}
        calib = {"token": _token(rng), "sensor_token": sensor["token"], "translation": [0, 0, 0], "rotation": [1, 0, 0, 0], "camera_intrinsic": []}
        tables["sensor"].append(sensor)
        tables["calibrated_sensor"].append(calib)
        sensors[channel] = calib["token"]
    scenes = [("scene-0061", "Parked truck, construction, intersection", "singapore-onenorth"),
              ("scene-0103", "Night, peds, rain", "boston-seaport"),
              ("scene-0553", "Wait at intersection, bicycle", "singapore-hollandvillage")]
    timestamp = 1532402927612460
    for s_index, (name, description, location) in enumerate(scenes):
        log = {"token": _token(rng), "logfile": "n015-2018-07-24-11-22-45+0800", "vehicle": "n015", "date_captured": "2018-07-24", "location": location}
        tables["log"].append(log)
        sample_tokens = [_token(rng) for _ in range(3)]
        scene = {"token": _token(rng), "name": name, "description": description, "log_token": log["token"], "nbr_samples": 3,
                 "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1]}
        tables["scene"].append(scene)
        for k, token in enumerate(sample_tokens):
            timestamp += 500_000
            tables["sample"].append({"token": token, "timestamp": timestamp, "scene_token": scene["token"],
                                     "prev": sample_tokens[k - 1] if k else "", "next": sample_tokens[k + 1] if k < 2 else ""})
            for channel in ("CAM_FRONT", "CAM_BACK"):
                for key_frame in (True, False):
                    folder = "samples" if key_frame else "sweeps"
                    ts = timestamp + (0 if key_frame else 250_000)
                    filename = f"{folder}/{channel}/n015-2018-07-24-11-22-45+0800__{channel}__{ts}.jpg"
                    (ns / filename).parent.mkdir(parents=True, exist_ok=True)
                    image = _crop(photos[(s_index + k) % len(photos)], (1600, 900), rng, dark=s_index == 1)
                    (ns / filename).write_bytes(_jpeg(image))
                    tables["sample_data"].append({
                        "token": _token(rng), "sample_token": token, "ego_pose_token": _token(rng),
                        "calibrated_sensor_token": sensors[channel], "filename": filename, "fileformat": "jpg",
                        "width": 1600, "height": 900, "timestamp": ts, "is_key_frame": key_frame, "prev": "", "next": "",
                    })
    (ns / version).mkdir(parents=True)
    for name, rows in tables.items():
        (ns / version / f"{name}.json").write_text(json.dumps(rows))
    return ns


def _quaternion(matrix) -> list:
    """``[w, x, y, z]`` of a rotation matrix (nuScenes' order)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(matrix).as_quat()
    return [float(w), float(x), float(y), float(z)]


# Camera axes (x right, y down, z forward) in the ego frame (x forward, y left, z up).
_FACING = {"CAM_FRONT": [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], "CAM_BACK": [[0, 0, -1], [1, 0, 0], [0, -1, 0]]}
# Each sample's ego is turned 90 degrees left of the global axes (ego x = global y).
EGO_TURN = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=float)


def calibrate_nuscenes(ns: Path, version="v1.0-mini") -> tuple[dict, dict]:
    """Give :func:`make_nuscenes`' cameras real geometry: 1.5 m up, focal length 1000 px, the
    principal point at the image centre; each sample's ego at (100 + k, 50, 0) facing global +y.
    Adds the tables nuscenes-devkit's ``NuScenes`` needs to load (a map, the visibility levels,
    a category). Returns the tables as written and each sample token's ego position."""
    tables = {name: json.loads((ns / version / f"{name}.json").read_text()) for name in NUSCENES_TABLES}
    channel_of = {s["token"]: s["channel"] for s in tables["sensor"]}
    for sensor in tables["calibrated_sensor"]:
        channel = channel_of[sensor["sensor_token"]]
        if channel in _FACING:
            sensor.update({"translation": [0.0, 0.0, 1.5], "rotation": _quaternion(np.array(_FACING[channel])),
                           "camera_intrinsic": [[1000.0, 0, 800.0], [0, 1000.0, 450.0], [0, 0, 1]]})
    ego_position: dict = {}
    tables["ego_pose"] = []
    for record in tables["sample_data"]:
        position = ego_position.setdefault(record["sample_token"], [100.0 + len(ego_position), 50.0, 0.0])
        tables["ego_pose"].append({"token": record["ego_pose_token"], "translation": position, "rotation": _quaternion(EGO_TURN),
                                   "timestamp": record["timestamp"]})
    tables["category"] = [{"token": "c" * 32, "name": "vehicle.car", "description": "a car"}]
    tables["visibility"] = [{"token": str(k), "level": level, "description": level}
                            for k, level in enumerate(("v0-40", "v40-60", "v60-80", "v80-100"), start=1)]
    tables["map"] = [{"token": "m" * 32, "category": "semantic_prior", "filename": "maps/m.png",
                      "log_tokens": [log["token"] for log in tables["log"]]}]
    (ns / "maps").mkdir(exist_ok=True)
    Image.new("L", (8, 8)).save(ns / "maps" / "m.png")
    write_nuscenes_tables(ns, tables, version)
    return tables, ego_position


def nuscenes_annotation(token: str, sample_token: str, instance_token: str, center, size=(2.0, 4.0, 1.5), yaw=0.0) -> dict:
    """A ``sample_annotation`` record: ``size`` is width, length, height; ``yaw`` turns the box
    about the vertical from facing along the ego's x axis (global +y)."""
    c, s = np.cos(yaw), np.sin(yaw)
    rotation = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ EGO_TURN
    return {"token": token, "sample_token": sample_token, "instance_token": instance_token, "translation": [float(v) for v in center],
            "size": [float(v) for v in size], "rotation": _quaternion(rotation), "visibility_token": "4", "attribute_tokens": [],
            "num_lidar_pts": 12, "num_radar_pts": 1, "prev": "", "next": ""}


def write_nuscenes_tables(ns: Path, tables: dict, version="v1.0-mini") -> None:
    for name, rows in tables.items():
        (ns / version / f"{name}.json").write_text(json.dumps(rows))


def make_waymo(root: Path, photos, seed=0) -> Path:
    """Two segments, 3 frames x cameras FRONT(1) and SIDE_LEFT(4), row groups of 2 rows."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rng = np.random.default_rng(seed)
    waymo = root / "waymo"
    for split in ("training", "validation"):
        (waymo / split / "camera_image").mkdir(parents=True)
        (waymo / split / "stats").mkdir(parents=True)
        for s in range(2 if split == "training" else 1):
            segment = f"{10017090168044687777 + s}_6380_000_6400_000"
            rows = {"key.segment_context_name": [], "key.frame_timestamp_micros": [], "key.camera_name": [],
                    "[CameraImageComponent].image": [], "[CameraImageComponent].pose.transform": [],
                    "[CameraImageComponent].velocity.linear_velocity.x": []}
            for f in range(3):
                for camera in (1, 4):
                    rows["key.segment_context_name"].append(segment)
                    rows["key.frame_timestamp_micros"].append(1550083467346370 + f * 100_000)
                    rows["key.camera_name"].append(camera)
                    size = (1920, 1280) if camera == 1 else (1920, 886)
                    rows["[CameraImageComponent].image"].append(_jpeg(_crop(photos[(s + f) % len(photos)], size, rng, dark=s == 1)))
                    rows["[CameraImageComponent].pose.transform"].append(list(rng.normal(size=16)))
                    rows["[CameraImageComponent].velocity.linear_velocity.x"].append(float(rng.normal()))
            table = pa.table({**rows, "key.frame_timestamp_micros": pa.array(rows["key.frame_timestamp_micros"], pa.int64()),
                              "key.camera_name": pa.array(rows["key.camera_name"], pa.int8()),
                              "[CameraImageComponent].image": pa.array(rows["[CameraImageComponent].image"], pa.binary())})
            pq.write_table(table, waymo / split / "camera_image" / f"{segment}.parquet", row_group_size=2)
            stats = pa.table({
                "key.segment_context_name": [segment] * 3,
                "key.frame_timestamp_micros": pa.array([1550083467346370 + f * 100_000 for f in range(3)], pa.int64()),
                "[StatsComponent].time_of_day": ["Night" if s == 1 else "Day"] * 3,
                "[StatsComponent].location": ["location_sf"] * 3,
                "[StatsComponent].weather": ["sunny"] * 3,
            })
            pq.write_table(stats, waymo / split / "stats" / f"{segment}.parquet")
    return waymo


def add_waymo_camera_boxes(waymo: Path) -> dict:
    """A ``camera_box`` file beside each ``camera_image`` file: two boxes (types 1 and 2) per
    camera image. Returns the FRONT camera's object ids with their type."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    (waymo / "training" / "camera_box").mkdir()
    expected = {}
    for path in sorted((waymo / "training" / "camera_image").glob("*.parquet")):
        keys = pq.read_table(path, columns=["key.segment_context_name", "key.frame_timestamp_micros", "key.camera_name"]).to_pylist()
        rows = []
        for k, key in enumerate(keys):
            for j in range(2):
                box = {"key.camera_object_id": f"obj-{k}-{j}", "[CameraBoxComponent].box.center.x": 300.0 + 200 * j,
                       "[CameraBoxComponent].box.center.y": 400.0, "[CameraBoxComponent].box.size.x": 120.0,
                       "[CameraBoxComponent].box.size.y": 80.0, "[CameraBoxComponent].type": 1 + j,
                       "[CameraBoxComponent].difficulty_level.detection": 1}
                rows.append({**key, **box})
                if key["key.camera_name"] == 1:
                    frame = f"{key['key.segment_context_name']}_{key['key.frame_timestamp_micros']}_1"
                    expected[f"{frame}:obj-{k}-{j}"] = 1 + j
        table = pa.Table.from_pylist(rows)
        pq.write_table(table.set_column(2, "key.camera_name", table["key.camera_name"].cast(pa.int8())),
                       waymo / "training" / "camera_box" / path.name)
    return expected


def make_bdd100k(root: Path, photos, seed=0) -> Path:
    rng = np.random.default_rng(seed)
    bdd = root / "bdd100k"
    frames = {"train": [], "val": []}
    for split, count in (("train", 6), ("val", 2)):
        (bdd / "images" / "100k" / split).mkdir(parents=True)
        for k in range(count):
            name = f"{rng.integers(0, 2**32):08x}-{rng.integers(0, 2**32):08x}.jpg"
            night = split == "train" and k == 0
            _crop(photos[k % len(photos)], (1280, 720), rng, dark=night).save(bdd / "images" / "100k" / split / name, quality=85)
            labels = None if k == 1 else [{"id": str(i), "category": "car" if i % 2 == 0 else "pedestrian",
                                           "box2d": {"x1": 0, "y1": 0, "x2": 10, "y2": 10}} for i in range(k + 1)]
            frames[split].append({"name": name, "timestamp": 10000,
                                  "attributes": {"weather": "snowy" if night else "clear", "scene": "city street",
                                                 "timeofday": "night" if night else "daytime"},
                                  "labels": labels})
    (bdd / "labels" / "det_20").mkdir(parents=True)
    for split, rows in frames.items():
        (bdd / "labels" / "det_20" / f"det_{split}.json").write_text(json.dumps(rows))
    return bdd, frames


COCO_CATEGORIES = [{"id": 1, "name": "person", "supercategory": "person"}, {"id": 10, "name": "traffic light", "supercategory": "outdoor"}]


def make_coco(root: Path, photos, count=10, seed=0) -> tuple[Path, Path, dict]:
    """A COCO set: ``images/<file_name>`` and ``annotations/instances_train.json``. Image ids are
    not file-name numbers (as in real COCO, where they only look alike); image k has k % 3 persons
    and one traffic light when k is even; one image of the file is missing on disk and one is
    not an image."""
    rng = np.random.default_rng(seed)
    images_dir = root / "images" / "train"
    images_dir.mkdir(parents=True)
    images, annotations = [], []
    for k in range(count):
        image_id = 1000 + 7 * k
        name = f"{k:012d}.jpg"
        size = (320, 240) if k % 2 else (240, 320)
        if k == count - 1:
            pass  # listed in the file, absent from the folder
        elif k == count - 2:
            (images_dir / name).write_bytes(b"not a jpeg at all")
        else:
            _crop(photos[k % len(photos)], size, rng, dark=k == 0).save(images_dir / name, quality=85)
        images.append({"id": image_id, "file_name": name, "width": size[0], "height": size[1]})
        for _ in range(k % 3):
            annotations.append({"id": len(annotations) + 1, "image_id": image_id, "category_id": 1, "bbox": [0, 0, 5, 5], "iscrowd": 0})
        if k % 2 == 0:
            annotations.append({"id": len(annotations) + 1, "image_id": image_id, "category_id": 10, "bbox": [1, 1, 2, 2], "iscrowd": int(k == 4)})
    data = {"info": {"description": "fake"}, "images": images, "annotations": annotations, "categories": COCO_CATEGORIES}
    (root / "annotations").mkdir()
    annotation_file = root / "annotations" / "instances_train.json"
    annotation_file.write_text(json.dumps(data))
    return images_dir, annotation_file, data


def make_hf(root: Path, photos, count=9, seed=0):
    """One small image dataset written by the ``datasets`` library three ways: ``disk``
    (Dataset.save_to_disk), ``dict`` (DatasetDict.save_to_disk, train and test) and ``parquet``
    (two Hub-style shards, data/train-0000k-of-00002.parquet). Row 3's image bytes are not an image."""
    import datasets

    rng = np.random.default_rng(seed)
    images = [{"bytes": _jpeg(_crop(photos[k % len(photos)], (96, 64), rng, dark=k == 0)), "path": None} for k in range(count)]
    images[3] = {"bytes": b"definitely not an image", "path": None}
    columns = {"image": images, "uid": [f"img-{k:03d}" for k in range(count)], "label": [k % 2 for k in range(count)],
               "weather": ["night" if k == 0 else "clear" for k in range(count)]}
    features = datasets.Features({"image": datasets.Image(), "uid": datasets.Value("string"),
                                  "label": datasets.ClassLabel(names=["china", "flower"]), "weather": datasets.Value("string")})
    data = datasets.Dataset.from_dict(columns, features=features)
    data.save_to_disk(str(root / "disk"))
    datasets.DatasetDict({"train": data, "test": data.select(range(2))}).save_to_disk(str(root / "dict"))
    (root / "parquet" / "data").mkdir(parents=True)
    for k in range(2):
        data.shard(2, k, contiguous=True).to_parquet(str(root / "parquet" / "data" / f"train-{k:05d}-of-00002.parquet"))
    return root, columns


def make_webdataset(root: Path, photos, shards=3, per_shard=4, seed=0):
    """Tar shards as WebDataset writes them: ``train-00000{0..2}.tar``, each sample a key with
    ``.jpg``, ``.cls`` and ``.json`` members. Shard 1 holds a key whose .jpg is not an image and a
    key with no image; the last shard is truncated in its last member's data."""
    import tarfile

    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    keys = []
    for s in range(shards):
        path = root / f"train-{s:06d}.tar"
        with tarfile.open(path, "w") as tar:
            for k in range(per_shard):
                key = f"s{s}/{s * per_shard + k:06d}"
                image = _jpeg(_crop(photos[k % len(photos)], (96, 64), rng, dark=(s, k) == (0, 0)))
                if (s, k) == (1, 1):
                    image = b"this is not an image"
                members = {"jpg": image, "cls": str(k % 2).encode(), "json": json.dumps({"weather": "night" if (s, k) == (0, 0) else "clear"}).encode()}
                if (s, k) == (1, 2):
                    members.pop("jpg")
                for extension, data in members.items():
                    info = tarfile.TarInfo(f"{key}.{extension}")
                    info.size = len(data)
                    tar.addfile(info, io.BytesIO(data))
                keys.append(key)
    last = root / f"train-{shards - 1:06d}.tar"
    data = last.read_bytes()
    # Cut inside the last sample's image data (its .jpg is the third-to-last member).
    with tarfile.open(last) as tar:
        members = tar.getmembers()
    cut = members[-3].offset_data + members[-3].size // 2
    last.write_bytes(data[:cut])
    return root, keys
