"""Real photos for the tests: scikit-image's sample images, as ``cv2.imread`` would give them."""
from __future__ import annotations

from functools import lru_cache

import numpy as np
from skimage import data


@lru_cache(maxsize=None)
def photo(name: str) -> np.ndarray:
    """A scikit-image photo as cv2.imread would give it (BGR, or 2-D gray)."""
    img = data.stereo_motorcycle()[0] if name == "motorcycle_left" else getattr(data, name)()
    return img if img.ndim == 2 else np.ascontiguousarray(img[:, :, ::-1])


def write_clip(path, image: np.ndarray, frames: int, shift: int = 0, size: tuple[int, int] = (320, 240)):
    """An MJPG .avi of ``frames`` frames: ``image`` resized to ``size`` (W, H), frame i rolled ``shift·i`` px
    sideways (so that the frames differ). Returns ``path``."""
    import cv2

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, size)
    base = cv2.resize(image, size)
    for i in range(frames):
        writer.write(np.roll(base, shift * i, axis=1))
    writer.release()
    return path
