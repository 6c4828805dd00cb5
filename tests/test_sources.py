import json
import os

import pytest

from datasetequity.sources import FolderSource, ManifestSource, available_sources, create_source, resolve_source

from conftest import write_photos


def test_folder_recursive_ids_sorted(tmp_path, china):
    write_photos(tmp_path / "b", china, 2)
    write_photos(tmp_path / "a" / "deep", china, 1, fmt="png")
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / ".hidden").mkdir()
    write_photos(tmp_path / ".hidden", china, 1)
    upper = tmp_path / "UPPER.JPG"
    (tmp_path / "b" / "img_000.jpg").rename(upper)
    samples = FolderSource(tmp_path).samples()
    assert [s.sample_id for s in samples] == ["UPPER", "a/deep/img_000", "b/img_001"]
    assert [s.relpath for s in samples] == ["UPPER.JPG", "a/deep/img_000.png", "b/img_001.jpg"]
    assert all(s.path.is_file() for s in samples)


def test_folder_extensions(tmp_path, china):
    from PIL import Image

    for ext in ("jpg", "jpeg", "png", "bmp", "webp", "tif", "tiff"):
        Image.fromarray(china[:20, :20]).save(tmp_path / f"x_{ext}.{ext}")
    assert len(FolderSource(tmp_path).samples()) == 7


def test_folder_id_collision_is_refused(tmp_path, china):
    write_photos(tmp_path, china, 1, fmt="jpg")
    write_photos(tmp_path, china, 1, fmt="png")
    with pytest.raises(ValueError, match="share the sample id 'img_000'"):
        FolderSource(tmp_path).samples()


def test_folder_symlink_loop_does_not_hang(tmp_path, china):
    write_photos(tmp_path / "a", china, 1)
    os.symlink(tmp_path, tmp_path / "a" / "loop")
    assert [s.sample_id for s in FolderSource(tmp_path).samples()] == ["a/img_000"]


def test_folder_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        FolderSource(tmp_path / "nope")
    (tmp_path / "file.jpg").write_bytes(b"x")
    with pytest.raises(NotADirectoryError, match="expected a folder"):
        FolderSource(tmp_path / "file.jpg")


def test_manifest_csv_and_jsonl(tmp_path, china):
    paths = write_photos(tmp_path / "imgs", china, 2)
    (tmp_path / "m.csv").write_text("id,path,weather\nfirst,imgs/img_000.jpg,rain\nsecond,imgs/img_001.jpg,sun\n")
    samples = ManifestSource(tmp_path / "m.csv").samples()
    assert [s.sample_id for s in samples] == ["first", "second"]
    assert samples[0].path == tmp_path / "imgs" / "img_000.jpg"
    assert samples[1].metadata == {"weather": "sun"}
    lines = [{"sample_id": "x", "path": str(paths[1])}, {"sample_id": "y", "path": "imgs/img_000.jpg"}]
    (tmp_path / "m.jsonl").write_text("\n".join(json.dumps(l) for l in lines) + "\n\n")
    samples = resolve_source(tmp_path / "m.jsonl").samples()
    assert [s.sample_id for s in samples] == ["x", "y"] and samples[0].path == paths[1]


def test_manifest_errors(tmp_path):
    (tmp_path / "dup.csv").write_text("id,path\na,x.jpg\nb,y.jpg\na,z.jpg\n")
    with pytest.raises(ValueError, match=r"dup.csv:4: duplicate sample id 'a' \(first on line 2\)"):
        ManifestSource(tmp_path / "dup.csv").samples()
    (tmp_path / "cols.csv").write_text("name,file\na,x.jpg\n")
    with pytest.raises(ValueError, match="expected columns 'id' and 'path'"):
        ManifestSource(tmp_path / "cols.csv").samples()
    (tmp_path / "out.csv").write_text("id,path\na,../elsewhere/x.jpg\n")
    with pytest.raises(ValueError, match="outside the manifest's folder"):
        ManifestSource(tmp_path / "out.csv").samples()
    assert ManifestSource(tmp_path / "out.csv", allow_outside_root=True).samples()[0].sample_id == "a"
    (tmp_path / "bad.jsonl").write_text('{"id": "a", "path": "x.jpg"}\n[1, 2]\n')
    with pytest.raises(ValueError, match="bad.jsonl:2: expected a JSON object"):
        ManifestSource(tmp_path / "bad.jsonl").samples()
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ManifestSource(tmp_path / "none.csv")


def test_registry():
    assert {"folder", "manifest"} <= set(available_sources())
    with pytest.raises(ValueError, match=r"unknown dataset 'kittyy'; expected one of \["):
        create_source("kittyy", ".")


def test_resolve_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="expected a folder of images or a CSV/JSONL manifest"):
        resolve_source(tmp_path / "missing")
    (tmp_path / "x.txt").write_text("")
    with pytest.raises(ValueError, match="neither a folder nor"):
        resolve_source(tmp_path / "x.txt")
