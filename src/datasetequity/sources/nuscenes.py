"""nuScenes: key-frame camera images, read straight from the JSON tables (no devkit needed).

The sample id is the 32-hex sample token, as BEVFormer / mmdetection3d infos carry it. With
several cameras a sample has several images; ``camera_images`` lists them and the pipeline
combines their embeddings (mean or concatenation).
"""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import numpy as np

from .base import Sample, Source, read_json_list, read_split_file
from .objects import FrameObject
from .registry import register_source

__all__ = ["CAMERAS", "NuScenesSource", "devkit_splits"]

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
# The two mini splits, as listed in shared/DATASETS.md.
MINI_SPLITS = {
    "mini_train": ["scene-0061", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-1077", "scene-1094", "scene-1100"],
    "mini_val": ["scene-0103", "scene-0916"],
}
_DEVKIT_SPLITS = ("train", "val", "test", "train_detect", "train_track")
_WEATHER_WORDS = {"rain": "rain", "night": "night"}


def devkit_splits(path=None) -> dict[str, list[str]]:
    """Scene-name lists of the official splits, read from an installed nuscenes-devkit.

    The devkit's ``nuscenes/utils/splits.py`` is parsed, never imported or run (the
    devkit pins numpy < 2 and pulls OpenCV; ``pip install --no-deps nuscenes-devkit`` is
    enough for this). ``path`` points at another copy of that file.
    """
    if path is None:
        spec = importlib.util.find_spec("nuscenes")
        if spec is None or not spec.submodule_search_locations:
            raise FileNotFoundError(
                "the nuScenes train/val/test scene lists come from nuscenes-devkit: "
                "pip install --no-deps nuscenes-devkit, or pass a scene list with --split-file"
            )
        path = Path(list(spec.submodule_search_locations)[0]) / "utils" / "splits.py"
    tree = ast.parse(Path(path).read_text(encoding="utf-8"))
    lists: dict[str, list[str]] = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            try:
                value = ast.literal_eval(node.value)
            except ValueError:
                continue
            if isinstance(value, list) and all(isinstance(v, str) for v in value):
                lists[node.targets[0].id] = value
    if "train_detect" in lists and "train_track" in lists:
        lists["train"] = sorted(set(lists["train_detect"] + lists["train_track"]))
    missing = [s for s in ("train", "val", "test") if s not in lists]
    if missing:
        raise ValueError(f"{path}: no scene list for {missing}; not a nuscenes-devkit splits.py?")
    return lists


def _table(folder: Path, name: str) -> list:
    path = folder / f"{name}.json"
    if not path.is_file():
        raise FileNotFoundError(f"nuScenes table {name}.json not found: expected {path}")
    return read_json_list(path, "records")


@register_source("nuscenes")
class NuScenesSource(Source):
    """Key frames of a nuScenes split, one sample per sample token.

    Parameters
    ----------
    root : path
        The folder holding ``samples/`` and ``v1.0-*/``.
    version : str, default="v1.0-trainval"
    split : str, default="train"
        ``train``, ``val``, ``test`` (scene lists from nuscenes-devkit, see
        :func:`devkit_splits`), ``mini_train``, ``mini_val``, or ``all`` (every scene in
        the version's ``scene.json``).
    split_file : path, optional
        A text file of scene names, one per line, instead of a named split.
    cameras : sequence of str, default=("CAM_FRONT",)

    The bank gains ``scene``, ``location`` (from ``log.json``), ``description`` and the
    flags ``night`` / ``rain`` read from the scene description's words.
    """

    name = "nuscenes"

    def __init__(self, root, version: str = "v1.0-trainval", split: str = "train", split_file=None,
                 cameras=("CAM_FRONT",)):
        super().__init__(root)
        if isinstance(cameras, str):
            cameras = [c.strip() for c in cameras.split(",") if c.strip()]
        unknown = [c for c in cameras if c not in CAMERAS]
        if unknown or not cameras:
            raise ValueError(f"unknown nuScenes camera(s) {unknown or cameras}; expected some of {CAMERAS}")
        self.version, self.split, self.split_file, self.cameras = version, split, split_file, tuple(cameras)
        self.tables = self.root / version
        if not self.tables.is_dir():
            raise FileNotFoundError(f"nuScenes version {version!r} not found: expected the folder {self.tables}")

    def _read(self, name: str) -> list:
        """A table of the version; while ``objects`` runs, each is parsed once (it lists the
        frames with ``samples`` and then reads sample_data, the largest table, again)."""
        cache = getattr(self, "_tables_read", None)
        if cache is None:
            return _table(self.tables, name)
        if name not in cache:
            cache[name] = _table(self.tables, name)
        return cache[name]

    def describe(self) -> dict:
        return super().describe() | {"version": self.version, "split": self.split, "cameras": list(self.cameras),
                                     "split_file": str(Path(self.split_file).resolve()) if self.split_file else None}

    def _scene_names(self, scenes: list) -> set[str]:
        if self.split_file is not None:
            return set(read_split_file(self.split_file, "nuScenes scene list"))
        if self.split == "all":
            return {s["name"] for s in scenes}
        if self.split in MINI_SPLITS:
            return set(MINI_SPLITS[self.split])
        if self.split in _DEVKIT_SPLITS:
            return set(devkit_splits()[self.split])
        raise ValueError(f"unknown nuScenes split {self.split!r}; expected train, val, test, mini_train, mini_val or all")

    def samples(self) -> list[Sample]:
        sensors = {s["token"]: s for s in self._read("sensor")}
        calibrated = {c["token"]: sensors[c["sensor_token"]]["channel"] for c in self._read("calibrated_sensor")}
        scenes = self._read("scene")
        logs = {log["token"]: log for log in self._read("log")}
        wanted = self._scene_names(scenes)
        missing = wanted - {s["name"] for s in scenes}
        if missing and self.split_file is None and len(missing) == len(wanted):
            raise ValueError(f"none of the {len(wanted)} scenes of split {self.split!r} is in {self.tables / 'scene.json'}; wrong --version?")
        scene_of = {s["token"]: s for s in scenes if s["name"] in wanted}
        keyframes = [s for s in self._read("sample") if s["scene_token"] in scene_of]
        images: dict[str, dict[str, str]] = {}
        keep = {s["token"] for s in keyframes}
        for record in self._read("sample_data"):
            if not record.get("is_key_frame") or record["sample_token"] not in keep:
                continue
            channel = calibrated.get(record["calibrated_sensor_token"])
            if channel in self.cameras:
                images.setdefault(record["sample_token"], {})[channel] = record["filename"]
        samples = []
        for sample in sorted(keyframes, key=lambda s: (scene_of[s["scene_token"]]["name"], s["timestamp"])):
            files = images.get(sample["token"], {})
            absent = [c for c in self.cameras if c not in files]
            scene = scene_of[sample["scene_token"]]
            description = scene.get("description", "")
            metadata = {
                "scene": scene["name"],
                "location": logs.get(scene.get("log_token"), {}).get("location"),
                "description": description,
                **{flag: word in description.lower() for word, flag in _WEATHER_WORDS.items()},
                "timestamp": sample["timestamp"],
            }
            if absent:
                # Kept, so the pipeline reports the missing image rather than dropping it silently.
                files = {**files, **{c: f"samples/{c}/<missing key frame for {sample['token']}>" for c in absent}}
            paths = [self.root / files[c] for c in self.cameras]
            samples.append(Sample(sample["token"], paths[0], files[self.cameras[0]], metadata, views=tuple(paths[1:])))
        return samples

    def objects(self) -> list[FrameObject]:
        """Every ``sample_annotation`` of the split's key frames, projected into each chosen
        camera it is seen by; id ``<annotation token>:<camera>``.

        The 3-D box (``translation``, ``size`` w, l, h, ``rotation``) goes from the global
        frame into the camera through the image's ego pose and calibrated sensor, as the
        devkit's ``export_2d_annotations_as_json`` does: the corners in front of the camera
        are projected with ``camera_intrinsic`` and their extent, clipped to the image, is
        the 2-D box. An annotation seen by none of the cameras is recorded in ``skipped``.
        Flags: ``visibility`` (the devkit's 1-4 level token), ``num_lidar_pts``,
        ``num_radar_pts``; the class is the category name (``vehicle.car``).
        """
        self._tables_read = {}
        try:
            return self._objects()
        finally:
            del self._tables_read

    def _objects(self) -> list[FrameObject]:
        frames = {sample.sample_id: sample for sample in self.samples()}
        sensors = {s["token"]: s for s in self._read("sensor")}
        calibrated = {c["token"]: c for c in self._read("calibrated_sensor")}
        poses = {p["token"]: p for p in self._read("ego_pose")}
        categories = {c["token"]: c["name"] for c in self._read("category")}
        instances = {i["token"]: categories.get(i["category_token"], "unknown") for i in self._read("instance")}
        views: dict[str, list] = {}
        for record in self._read("sample_data"):
            if not record.get("is_key_frame") or record["sample_token"] not in frames:
                continue
            sensor = calibrated[record["calibrated_sensor_token"]]
            channel = sensors[sensor["sensor_token"]]["channel"]
            if channel in self.cameras:
                views.setdefault(record["sample_token"], []).append((channel, record, sensor, poses[record["ego_pose_token"]]))
        objects = []
        for annotation in self._read("sample_annotation"):
            frame = frames.get(annotation["sample_token"])
            if frame is None:
                continue  # another split's key frame
            corners = box_corners(annotation["translation"], annotation["size"], annotation["rotation"])
            seen = False
            for channel, record, sensor, pose in sorted(views.get(annotation["sample_token"], []), key=lambda v: self.cameras.index(v[0])):
                box = project_box(corners, pose, sensor, record.get("width", 1600), record.get("height", 900))
                if box is None:
                    continue
                seen = True
                flags = {"camera": channel, "visibility": str(annotation.get("visibility_token", "")),
                         "num_lidar_pts": int(annotation.get("num_lidar_pts", -1)), "num_radar_pts": int(annotation.get("num_radar_pts", -1))}
                image = (self.root / record["filename"], None)
                objects.append(FrameObject(f"{annotation['token']}:{channel}", frame, instances.get(annotation["instance_token"], "unknown"),
                                           tuple(float(v) for v in np.round(box, 3)), flags, image=image))
            if not seen:
                self.skipped.append((annotation["token"], frame.relpath, "objects",
                                     f"annotation {annotation['token']} is in view of none of the cameras {', '.join(self.cameras)}"))
        return objects


def quaternion_matrix(q) -> np.ndarray:
    """The rotation matrix of a unit quaternion ``[w, x, y, z]`` (nuScenes' order)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def box_corners(center, size, rotation) -> np.ndarray:
    """The 8 corners (3, 8) of a nuScenes box: ``size`` is width, length, height; the box's
    x axis runs along its length (the devkit's ``Box.corners`` order)."""
    width, length, height = size
    x = length / 2 * np.array([1, 1, 1, 1, -1, -1, -1, -1])
    y = width / 2 * np.array([1, -1, -1, 1, 1, -1, -1, 1])
    z = height / 2 * np.array([1, 1, -1, -1, 1, 1, -1, -1])
    return quaternion_matrix(rotation) @ np.vstack([x, y, z]) + np.asarray(center, dtype=np.float64).reshape(3, 1)


def project_box(corners, pose: dict, sensor: dict, width: int, height: int):
    """A box's corners (global frame) -> its 2-D extent ``(x1, y1, x2, y2)`` in the camera's
    image, or None when no corner is in front of the camera or the extent misses the image."""
    points = quaternion_matrix(pose["rotation"]).T @ (corners - np.reshape(pose["translation"], (3, 1)))
    points = quaternion_matrix(sensor["rotation"]).T @ (points - np.reshape(sensor["translation"], (3, 1)))
    points = points[:, points[2] > 0]
    if points.shape[1] == 0:
        return None
    projected = np.asarray(sensor["camera_intrinsic"], dtype=np.float64) @ points
    xs, ys = projected[0] / projected[2], projected[1] / projected[2]
    x1, x2 = max(0.0, xs.min()), min(float(width), xs.max())
    y1, y2 = max(0.0, ys.min()), min(float(height), ys.max())
    if x2 <= x1 or y2 <= y1:
        return None
    return np.array([x1, y1, x2, y2])
