"""Decoding real photos in every mode and container the folders of real datasets hold."""

import io

import numpy as np
import pytest
from PIL import Image

from datasetequity.image_decode import DecodeError, decode_image


def encode(image: Image.Image, fmt: str, **kwargs) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, fmt, **kwargs)
    return buffer.getvalue()


@pytest.fixture(scope="module")
def photo(china):
    return Image.fromarray(china[100:260, 200:440])  # 240 x 160 real pixels


def test_rgb_jpeg_and_png(photo):
    for fmt in ("JPEG", "PNG"):
        out = decode_image(encode(photo, fmt))
        assert out.mode == "RGB" and out.size == photo.size


def test_format_read_from_content_not_extension(photo, tmp_path):
    (tmp_path / "really_png.jpg").write_bytes(encode(photo, "PNG"))
    (tmp_path / "really_gif.jpg").write_bytes(encode(photo.convert("P"), "GIF"))
    for name in ("really_png.jpg", "really_gif.jpg"):
        out = decode_image(tmp_path / name)
        assert out.mode == "RGB" and out.size == photo.size


def test_exif_orientation_is_applied(photo):
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise on display
    out = decode_image(encode(photo, "JPEG", exif=exif.tobytes()))
    assert out.size == (photo.height, photo.width)


def test_modes_become_rgb(photo):
    gray = photo.convert("L")
    assert np.array_equal(np.asarray(decode_image(encode(gray, "PNG")))[..., 0], np.asarray(gray))
    cmyk = decode_image(encode(photo.convert("CMYK"), "JPEG"))
    assert cmyk.mode == "RGB" and np.abs(np.asarray(cmyk, float) - np.asarray(photo, float)).mean() < 12
    palette = decode_image(encode(photo.convert("P"), "PNG"))
    assert palette.mode == "RGB"
    rgba = photo.convert("RGBA")
    rgba.putalpha(0)
    assert np.asarray(decode_image(encode(rgba, "PNG"))).min() == 255  # transparent -> white


def test_sixteen_bit_png_is_rescaled_not_clipped(photo):
    gray16 = (np.asarray(photo.convert("L"), dtype=np.uint16) * 257).astype(np.uint16)
    out = decode_image(encode(Image.fromarray(gray16), "PNG"))
    np.testing.assert_allclose(np.asarray(out)[..., 0], np.asarray(photo.convert("L")), atol=1)


def test_draft_decodes_smaller_jpeg(china):
    big = Image.fromarray(china).resize((1280, 860))
    out = decode_image(encode(big, "JPEG"), draft_size=(224, 224))
    assert 224 <= min(out.size) < 860 / 2 + 1
    assert decode_image(encode(big, "PNG"), draft_size=(224, 224)).size == (1280, 860)


@pytest.mark.parametrize(
    "data, match",
    [
        (b"", "empty image data"),
        (b"\x00\x01garbage" * 50, "not a recognised image format"),
    ],
)
def test_bad_bytes(data, match):
    with pytest.raises(DecodeError, match=match):
        decode_image(data)


def test_truncated_files(photo):
    for fmt in ("JPEG", "PNG"):
        data = encode(photo, fmt)
        with pytest.raises(DecodeError, match=f"cannot decode {fmt}"):
            decode_image(data[: len(data) // 2], name=f"x.{fmt.lower()}")


def test_decompression_bomb_refused_before_decoding(photo):
    data = encode(photo, "PNG")
    with pytest.raises(DecodeError, match=r"240x160 = 38,400 pixels is above the limit of 10,000"):
        decode_image(data, max_pixels=10_000)
    assert decode_image(data, max_pixels=38_400).size == (240, 160)
    assert Image.MAX_IMAGE_PIXELS is not None  # the global is restored


def test_file_errors_name_the_file(tmp_path):
    (tmp_path / "empty.jpg").write_bytes(b"")
    with pytest.raises(DecodeError, match="empty.jpg: empty file"):
        decode_image(tmp_path / "empty.jpg")
    with pytest.raises(DecodeError, match="missing.jpg: file not found"):
        decode_image(tmp_path / "missing.jpg")


def test_decoding_threads_leave_pillows_limit_as_it_was(photo):
    """The local engine decodes in one thread per core; Pillow's limit is process-wide."""
    from concurrent.futures import ThreadPoolExecutor

    data = encode(photo, "JPEG")
    before = Image.MAX_IMAGE_PIXELS
    with ThreadPoolExecutor(8) as pool:
        sizes = set(pool.map(lambda _: decode_image(data).size, range(800)))
    assert sizes == {(240, 160)}
    assert Image.MAX_IMAGE_PIXELS == before  # was left None when two threads' set-and-restore interleaved
