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
        are projected with ``camera_intrinsic``, and the bounds of their convex hull
        intersected with the image are the 2-D box (:func:`project_box`). Recorded in
        ``skipped``, with the reason: an annotation seen by none of the cameras, one whose
        sample token is not in ``sample.json``, one whose translation, size or rotation is not
        finite (or its size not > 0), and a box partly in a camera's view with fewer than 3
        corners in front of it (no area to crop; the devkit's function raises on it).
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
        every_sample = {s["token"] for s in self._read("sample")}
        table = self.tables / "sample_annotation.json"
        objects = []
        for annotation in self._read("sample_annotation"):
            frame = frames.get(annotation.get("sample_token"))
            if frame is None:
                if annotation.get("sample_token") not in every_sample:
                    self.skipped.append((str(annotation.get("token")), str(table), "objects",
                                         f"annotation {annotation.get('token')} names sample token {annotation.get('sample_token')!r}, "
                                         f"which is not in {self.tables / 'sample.json'}"))
                continue  # else another split's key frame
            problem = _box_problem(annotation)
            if problem:
                self.skipped.append((str(annotation.get("token")), frame.relpath, "objects", f"annotation {annotation.get('token')} {problem}"))
                continue
            corners = box_corners(annotation["translation"], annotation["size"], annotation["rotation"])
            seen = False
            for channel, record, sensor, pose in sorted(views.get(annotation["sample_token"], []), key=lambda v: self.cameras.index(v[0])):
                try:
                    box = project_box(corners, pose, sensor, record.get("width", 1600), record.get("height", 900))
                except UnboxableError as error:
                    seen = True  # in view, and recorded as such
                    self.skipped.append((f"{annotation['token']}:{channel}", record["filename"], "objects",
                                         f"annotation {annotation['token']} in {channel}: {error}; not boxed"))
                    continue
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


def _box_problem(annotation: dict) -> str | None:
    """Why an annotation's 3-D box cannot be placed (a missing, non-finite or empty translation,
    size or rotation), or None."""
    for key, length in (("translation", 3), ("size", 3), ("rotation", 4)):
        value = annotation.get(key)
        try:
            array = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            return f"has a {key} that is not {length} numbers: {value!r}"
        if array.shape != (length,) or not np.isfinite(array).all():
            return f"has a {key} that is not {length} finite numbers: {value!r}"
    if not (np.asarray(annotation["size"], dtype=np.float64) > 0).all():
        return f"has a size (width, length, height) that is not > 0: {annotation['size']!r}"
    if not np.linalg.norm(annotation["rotation"]) > 0:
        return f"has a zero rotation quaternion: {annotation['rotation']!r}"
    return None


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


class UnboxableError(ValueError):
    """A box partly in a camera's view that has no 2-D box: fewer than 3 of its corners are in
    front of the camera, so their projections span no area (nuscenes-devkit's
    ``export_2d_annotations_as_json`` raises on such a box)."""


def project_box(corners, pose: dict, sensor: dict, width: int, height: int):
    """A box's corners (global frame) -> its 2-D box ``(x1, y1, x2, y2)`` in the camera's image, as
    nuscenes-devkit's ``export_2d_annotations_as_json`` computes it: the corners in front of the
    camera are projected, and the bounds of their convex hull intersected with the image
    rectangle are the box. None when the hull misses the image (or meets it in no area).
    Raises :class:`UnboxableError` for a box of which fewer than 3 corners are in front of the
    camera and whose projection still reaches the image."""
    points = quaternion_matrix(pose["rotation"]).T @ (corners - np.reshape(pose["translation"], (3, 1)))
    points = quaternion_matrix(sensor["rotation"]).T @ (points - np.reshape(sensor["translation"], (3, 1)))
    points = points[:, points[2] > 0]
    if points.shape[1] == 0:
        return None
    projected = np.asarray(sensor["camera_intrinsic"], dtype=np.float64) @ points
    corners_2d = np.stack([projected[0] / projected[2], projected[1] / projected[2]], axis=1)
    clipped = clip_to_rectangle(convex_hull(corners_2d), float(width), float(height))
    if len(clipped) == 0:
        return None
    if points.shape[1] < 3:
        raise UnboxableError(f"only {points.shape[1]} of its 8 corners are in front of the camera, so its projection "
                             "spans no area (the box is mostly behind the camera)")
    x1, y1 = clipped.min(axis=0)
    x2, y2 = clipped.max(axis=0)
    if x2 <= x1 or y2 <= y1:
        return None
    return np.array([x1, y1, x2, y2])


def convex_hull(points: np.ndarray) -> np.ndarray:
    """The convex hull (k, 2) of 2-D points, counter-clockwise (Andrew's monotone chain)."""
    unique = np.unique(np.asarray(points, dtype=np.float64), axis=0)  # sorted by x, then y
    if len(unique) < 3:
        return unique

    def turns_left(a, b, c) -> bool:
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]) > 0

    def half(ordered):
        chain: list = []
        for point in ordered:
            while len(chain) >= 2 and not turns_left(chain[-2], chain[-1], point):
                chain.pop()
            chain.append(point)
        return chain[:-1]

    return np.array(half(unique) + half(unique[::-1]))


def clip_to_rectangle(polygon: np.ndarray, width: float, height: float) -> np.ndarray:
    """The part (k, 2) of a convex polygon (or a segment, or a point) inside the rectangle
    [0, width] x [0, height], by Sutherland-Hodgman clipping against each edge in turn."""
    vertices = [np.asarray(v, dtype=np.float64) for v in polygon]
    for axis, bound, keep_below in ((0, 0.0, False), (0, width, True), (1, 0.0, False), (1, height, True)):
        inside = (lambda v: v[axis] <= bound) if keep_below else (lambda v: v[axis] >= bound)
        clipped = []
        for k, current in enumerate(vertices):
            previous = vertices[k - 1]
            if inside(current) != inside(previous) and len(vertices) > 1:
                t = (bound - previous[axis]) / (current[axis] - previous[axis])
                clipped.append(previous + t * (current - previous))
            if inside(current):
                clipped.append(current)
        vertices = clipped
        if not vertices:
            break
    return np.array(vertices).reshape(-1, 2)
