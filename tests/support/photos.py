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
