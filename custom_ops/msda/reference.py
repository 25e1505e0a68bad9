"""numpy reference of ``sofi_edge::MSDeformAttn`` (slow, float64 inside).

Per level, bilinear sampling exactly as ``grid_sample(mode="bilinear",
padding_mode="zeros", align_corners=False)``: a location (x, y) in [0, 1] maps
to pixel coordinates (x·W − 0.5, y·H − 0.5) and each of the four corners adds
its value only when it lies inside the map.
"""
from __future__ import annotations

import numpy as np

# Bound on the gathered [N, chunk, M, P, D] float64 block, so the reference runs
# at encoder size without gigabytes of temporaries.
_MAX_GATHER_BYTES = 64 << 20


def _sample_level(value_l: np.ndarray, H: int, W: int, loc: np.ndarray, attn: np.ndarray) -> np.ndarray:
    """Attention-weighted bilinear samples of one level.

    value_l [N, H·W, M, D], loc [N, Q, M, P, 2], attn [N, Q, M, P] -> [N, Q, M, D].
    """
    N, _, M, D = value_l.shape
    x = loc[..., 0] * W - 0.5
    y = loc[..., 1] * H - 0.5
    with np.errstate(invalid="ignore"):  # NaN locations sample nothing
        x0 = np.floor(x)
        y0 = np.floor(y)
    fx, fy = x - x0, y - y0
    n_idx = np.arange(N)[:, None, None, None]
    m_idx = np.arange(M)[None, None, :, None]
    out = np.zeros(loc.shape[:3] + (D,))
    corners = ((0, 0, (1 - fy) * (1 - fx)), (0, 1, (1 - fy) * fx), (1, 0, fy * (1 - fx)), (1, 1, fy * fx))
    for dy, dx, weight in corners:
        xi, yi = x0 + dx, y0 + dy
        with np.errstate(invalid="ignore"):
            inside = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
        pos = np.where(inside, yi * W + xi, 0).astype(np.int64)
        gathered = value_l[n_idx, pos, m_idx]                    # [N, Q, M, P, D]
        w = np.where(inside, attn * weight, 0.0)                 # [N, Q, M, P]
        out += np.einsum("nqmp,nqmpd->nqmd", w, gathered)
    return out


def ms_deform_attn(value: np.ndarray, spatial_shapes: np.ndarray, level_start_index: np.ndarray,
                   sampling_locations: np.ndarray, attention_weights: np.ndarray) -> np.ndarray:
    """Multi-scale deformable attention core.

    value [N, S, M, D], spatial_shapes [L, 2] (H, W), level_start_index [L],
    sampling_locations [N, Lq, M, L, P, 2] (x, y in [0, 1]),
    attention_weights [N, Lq, M, L, P] -> float32 [N, Lq, M·D], channel m·D + d.
    """
    value = np.asarray(value, np.float64)
    loc = np.asarray(sampling_locations, np.float64)
    attn = np.asarray(attention_weights, np.float64)
    shapes = np.asarray(spatial_shapes, np.int64).reshape(-1, 2)
    starts = np.asarray(level_start_index, np.int64).reshape(-1)
    N, _, M, D = value.shape
    Lq, L, P = loc.shape[1], loc.shape[3], loc.shape[4]
    out = np.zeros((N, Lq, M, D))
    chunk = max(1, _MAX_GATHER_BYTES // max(1, N * M * P * D * 8))
    for q0 in range(0, Lq, chunk):
        q = slice(q0, q0 + chunk)
        for level in range(L):
            H, W = int(shapes[level, 0]), int(shapes[level, 1])
            value_l = value[:, starts[level]:starts[level] + H * W]
            out[:, q] += _sample_level(value_l, H, W, loc[:, q, :, level], attn[:, q, :, level])
    return out.reshape(N, Lq, M * D).astype(np.float32)
