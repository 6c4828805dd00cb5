"""A small bundled sample of real photos with a planted rare appearance, for the demo.

Made on demand from scikit-learn's two bundled photos (``china.jpg``, a temple by day,
and ``flower.jpg``): random crops by day, crops of the flower, and a few crops of the
temple darkened to look like night, the rare appearance the pipeline should find.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["make_sample_folder"]


def _crops(image: np.ndarray, count: int, rng, size=(320, 240)):
    from PIL import Image

    h, w = image.shape[:2]
    for _ in range(count):
        scale = rng.uniform(0.55, 0.9)
        ch, cw = int(h * scale), int(min(w, h * scale * size[0] / size[1]))
        top, left = rng.integers(0, h - ch + 1), rng.integers(0, w - cw + 1)
        crop = Image.fromarray(image[top : top + ch, left : left + cw]).resize(size, Image.BILINEAR)
        if rng.random() < 0.5:
            crop = crop.transpose(Image.FLIP_LEFT_RIGHT)
        yield np.asarray(crop)


def _night(pixels: np.ndarray, rng) -> np.ndarray:
    x = (pixels.astype(np.float32) / 255.0) ** 2.2 * 0.35
    x = x * np.array([0.75, 0.85, 1.25], np.float32)  # moonlit blue cast
    x = x + rng.normal(0, 0.015, x.shape).astype(np.float32)  # sensor noise
    return (np.clip(x, 0, 1) * 255 + 0.5).astype(np.uint8)


def make_sample_folder(dest, *, n_day: int = 30, n_flower: int = 12, n_night: int = 3, seed: int = 0) -> Path:
    """Write the demo sample (JPEG, 320x240) under ``dest``; return ``dest``.

    Layout: ``day/temple_NN.jpg``, ``flower/flower_NN.jpg``, ``night/temple_night_NN.jpg``.
    The folder names are ground truth, not input: the pipeline never sees them.
    """
    from PIL import Image
    from sklearn.datasets import load_sample_image

    dest = Path(dest)
    rng = np.random.default_rng(seed)
    temple, flower = load_sample_image("china.jpg"), load_sample_image("flower.jpg")
    groups = (
        ("day", "temple", temple, n_day, False),
        ("flower", "flower", flower, n_flower, False),
        ("night", "temple_night", temple, n_night, True),
    )
    for folder, stem, image, count, night in groups:
        (dest / folder).mkdir(parents=True, exist_ok=True)
        for k, pixels in enumerate(_crops(image, count, rng)):
            if night:
                pixels = _night(pixels, rng)
            Image.fromarray(pixels).save(dest / folder / f"{stem}_{k:02d}.jpg", quality=90)
    return dest
