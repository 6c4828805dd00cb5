"""Bytes or a path -> an RGB PIL image, decoded by content, with the usual traps handled.

EXIF orientation is applied; CMYK, 16-bit, grayscale, palette and alpha images become
8-bit RGB; images above a pixel limit are refused before their pixels are decoded; a
JPEG can be decoded straight to a reduced size in the DCT domain (``draft``).
"""

from __future__ import annotations

import io
import os
import threading
import warnings
from pathlib import Path

import numpy as np

__all__ = ["DEFAULT_MAX_PIXELS", "DecodeError", "decode_image"]

# Pillow's own refusal threshold (2 x Image.MAX_IMAGE_PIXELS).
DEFAULT_MAX_PIXELS = 178_956_970


class DecodeError(ValueError):
    """An image could not be decoded; the message names the file and the reason."""


def _to_rgb(image):
    from PIL import Image

    mode = image.mode
    if mode == "RGB":
        return image
    if mode in ("I;16", "I;16B", "I;16L", "I;16N", "I"):
        # 16-bit grayscale: Pillow's convert("RGB") would clip at 255, so rescale.
        array = np.asarray(image, dtype=np.float64)
        top = 65535.0 if mode.startswith("I;16") or array.max() > 255 else 255.0
        gray = np.clip(array / top * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return Image.fromarray(gray, "L").convert("RGB")
    if mode == "F":
        array = np.asarray(image, dtype=np.float64)
        low, high = np.nanmin(array), np.nanmax(array)
        scaled = np.zeros_like(array) if high <= low else (array - low) / (high - low)
        return Image.fromarray((scaled * 255 + 0.5).astype(np.uint8), "L").convert("RGB")
    if mode == "P":
        image = image.convert("RGBA" if "transparency" in image.info else "RGB")
        mode = image.mode
    if mode in ("RGBA", "LA", "PA", "RGBa", "La"):
        # Composite on white: transparent regions look like an empty page, not black.
        rgba = image.convert("RGBA")
        background = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
        return Image.alpha_composite(background, rgba).convert("RGB")
    return image.convert("RGB")


def decode_image(source, *, max_pixels: int = DEFAULT_MAX_PIXELS, draft_size: tuple[int, int] | None = None, name=None):
    """Decode an image file or its bytes to an 8-bit RGB ``PIL.Image``.

    Parameters
    ----------
    source : str, os.PathLike or bytes
        A path, or the encoded bytes. The format is read from the content, never from
        the file extension (a PNG named ``.jpg`` decodes as PNG).
    max_pixels : int, default=178_956_970
        Refuse images with more pixels than this (decompression-bomb guard), before
        decoding them.
    draft_size : (width, height) or callable, optional
        For JPEGs, let the decoder downscale by a power of two in the DCT domain while
        keeping at least this size (much faster for large photos). A callable gets the
        image's ``(width, height)`` and returns the size.
    name : str, optional
        What to call the image in error messages (defaults to the path).

    Returns
    -------
    PIL.Image.Image
        Mode ``"RGB"``, EXIF orientation applied.

    Raises
    ------
    DecodeError
        Empty, truncated, unreadable, unknown-format or too-large input.
    """
    if isinstance(source, (bytes, bytearray, memoryview)):
        label = name or "<bytes>"
        if len(source) == 0:
            raise DecodeError(f"{label}: empty image data (0 bytes)")
        return _decode_stream(io.BytesIO(source), label, max_pixels, draft_size)
    path = Path(os.fsdecode(source))
    label = name or str(path)
    try:
        # The file is read as the decoder asks, never whole: a multi-GB file that is no
        # image costs its header, not its size in memory.
        handle = open(path, "rb")
    except FileNotFoundError:
        raise DecodeError(f"{label}: file not found (broken symbolic link?)") from None
    except PermissionError:
        raise DecodeError(f"{label}: permission denied") from None
    except IsADirectoryError:
        raise DecodeError(f"{label}: is a directory, expected an image file") from None
    except OSError as error:
        raise DecodeError(f"{label}: cannot be read: {error.strerror or error}") from None
    with handle:
        try:
            empty = os.fstat(handle.fileno()).st_size == 0
        except OSError as error:
            raise DecodeError(f"{label}: cannot be read: {error.strerror or error}") from None
        if empty:
            raise DecodeError(f"{label}: empty file (0 bytes)")
        return _decode_stream(handle, label, max_pixels, draft_size)


# Pillow's bomb limit and the warnings filters are process-wide: decoding threads (the local
# engine runs one per core) must not interleave setting and restoring them, or one thread's
# "previous" value is another's temporary one and the user's limit is lost.
_PILLOW_GLOBALS = threading.Lock()


def _open(stream, label: str):
    from PIL import Image, UnidentifiedImageError

    with _PILLOW_GLOBALS:
        previous_limit = Image.MAX_IMAGE_PIXELS
        try:
            # Our own check (in _decode_stream) is the one that applies; keep Pillow's, made when
            # it reads the header, from firing first.
            Image.MAX_IMAGE_PIXELS = None
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                return Image.open(stream)
        except UnidentifiedImageError:
            raise DecodeError(f"{label}: not a recognised image format") from None
        except OSError as error:
            raise DecodeError(f"{label}: cannot be read: {error.strerror or error}") from None
        finally:
            Image.MAX_IMAGE_PIXELS = previous_limit


def _decode_stream(stream, label: str, max_pixels: int, draft_size):
    from PIL import ImageOps

    image = _open(stream, label)
    width, height = image.size
    if width * height > max_pixels:
        raise DecodeError(
            f"{label}: {width}x{height} = {width * height:,} pixels is above the limit of {max_pixels:,} "
            "(decompression-bomb guard; raise max_pixels / --max-pixels to allow it)"
        )
    if width == 0 or height == 0:
        raise DecodeError(f"{label}: image has zero size {width}x{height}")
    if draft_size is not None and image.format == "JPEG":
        wanted = draft_size(width, height) if callable(draft_size) else draft_size
        if wanted is not None:
            image.draft("RGB", tuple(int(v) for v in wanted))
    try:
        image.load()
        image = ImageOps.exif_transpose(image)
        return _to_rgb(image)
    except DecodeError:
        raise
    except (OSError, SyntaxError, ValueError) as error:
        reason = str(error) or type(error).__name__
        raise DecodeError(f"{label}: cannot decode {image.format or 'image'}: {reason}") from None
