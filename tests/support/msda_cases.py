"""MSDeformAttn test inputs and a one-node onnxruntime run, shared by the op's tests on both engines."""
from __future__ import annotations

import numpy as np
import onnxruntime as ort

from custom_ops import msda as custom_ops
from custom_ops.msda.graphs import level_table, msda_model

TOL = 1e-5

# name: (N, Lq, M, D, level shapes, P). Covers several levels, non-square
# levels, Lq != S, batch > 1, and D on both the specialised (16/32/64) and the
# generic code path.
CASES = {
    "one_level_square": (1, 9, 1, 4, [(4, 4)], 1),
    "sofi_like_small": (1, 40, 8, 32, [(8, 8), (4, 4)], 4),
    "batch3_nonsquare": (3, 11, 2, 5, [(3, 7), (6, 2), (1, 1)], 3),
    "four_levels_d16": (2, 17, 4, 16, [(10, 6), (5, 3), (3, 2), (2, 1)], 2),
    "d64_wide_level": (1, 13, 3, 64, [(2, 9), (7, 1)], 5),
    "d33_generic": (2, 6, 2, 33, [(5, 4)], 7),
}


def make_case(seed: int, N: int, Lq: int, M: int, D: int, shapes: list[tuple[int, int]], P: int) -> dict:
    """Random inputs; locations spread beyond [0, 1], a share of them exactly on borders."""
    rng = np.random.default_rng(seed)
    table, starts = level_table(shapes)
    S = int((table[:, 0] * table[:, 1]).sum())
    L = len(shapes)
    loc = rng.uniform(-0.3, 1.3, (N, Lq, M, L, P, 2)).astype(np.float32)
    for level, (H, W) in enumerate(shapes):
        on_level = loc[:, :, :, level]                         # view [N, Lq, M, P, 2]
        for axis, size in enumerate((W, H)):                  # x scales with W, y with H
            # pixel coordinates where a corner enters or leaves the map: -1 and size (nothing
            # left), -0.5 and size - 0.5 (loc 0 and 1), 0 and size - 1 (border pixel centres)
            pixels = np.array([-1.0, -0.5, 0.0, size - 1.0, size - 0.5, float(size)])
            pick = rng.random(on_level.shape[:-1]) < 1 / 3
            on_level[pick, axis] = rng.choice((pixels + 0.5) / size, size=int(pick.sum()))
    attn = rng.uniform(0.0, 1.0, (N, Lq, M, L, P)).astype(np.float32)
    attn /= attn.sum(axis=(3, 4), keepdims=True)             # softmax-like, as in the model
    value = rng.standard_normal((N, S, M, D)).astype(np.float32)
    return {"value": value, "spatial_shapes": table, "level_start_index": starts,
            "sampling_locations": loc, "attention_weights": attn}


def run_op(inputs: dict, threads: int = 1, baked_shapes: list[tuple[int, int]] | None = None,
           symbolic: bool = False) -> np.ndarray:
    """One MSDeformAttn node in an onnxruntime session with the built library."""
    _, _, M, D = inputs["value"].shape
    _, _, _, L, P, _ = inputs["sampling_locations"].shape
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    custom_ops.register(so)
    sess = ort.InferenceSession(msda_model(M, D, L, P, baked_shapes, symbolic=symbolic), so,
                                providers=["CPUExecutionProvider"])
    feed = {i.name: inputs[i.name] for i in sess.get_inputs()}
    return sess.run(None, feed)[0]
