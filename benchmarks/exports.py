"""Exported models for the benchmarks, made once and reused from the cache folder.

A cached file is keyed by arch, MSDA mode, opset, weights (``random`` or the
checkpoint's sha256) and a digest of the sofi-edge version and of the exporter's
sources, so editing the exporter or the models re-exports instead of timing a stale
graph. Files are written under a temporary name and renamed, so an interrupted
export never leaves a half file behind.
"""
from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from runtime.constants import DEFAULT_OPSET
from runtime.errors import SofiEdgeError
from runtime.provenance import file_sha256, package_version

REPO = Path(__file__).resolve().parents[1]
# What an export depends on besides its weights: the exporter and models, and the runtime-side
# declarations they read (architecture specs, constants, metadata schema, the custom op's names).
_SOURCES = ("export", "runtime/archs.py", "runtime/constants.py", "runtime/pipeline/metadata.py",
            "custom_ops/msda/constants.py")
NEEDS_TORCH = ("no cached export of {what} in {folder}, and exporting one needs PyTorch and onnx: install "
               "the export extra (pip install 'sofi-edge[export]'), or run the benchmark once where they are "
               "installed and copy the cache folder (--cache).")


class BenchError(SofiEdgeError):
    """A benchmark could not be prepared (model missing, export impossible)."""


def source_digest() -> str:
    """sha256 over the sofi-edge version and the exporter's Python sources (12 hex digits)."""
    h = hashlib.sha256(package_version().encode())
    for item in _SOURCES:
        path = REPO / item
        files = sorted(path.rglob("*.py")) if path.is_dir() else [path]
        for f in files:
            if f.is_file():
                h.update(str(f.relative_to(REPO)).encode())
                h.update(f.read_bytes())
    return h.hexdigest()[:12]


def weights_tag(checkpoint: str | Path | None) -> str:
    """``random`` or the checkpoint's short sha256."""
    return "random" if checkpoint is None else "ckpt" + file_sha256(checkpoint)[:12]


@contextmanager
def written_atomically(out: Path) -> Iterator[Path]:
    """A temporary path beside ``out`` to write to; renamed to ``out`` when the block succeeds, else removed."""
    tmp = out.with_name(f".{out.stem}.{os.getpid()}.onnx")
    try:
        yield tmp
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)


def export_path(folder: Path, arch: str, mode: str, opset: int, checkpoint: str | Path | None) -> Path:
    return folder / f"{arch}-{mode}-op{opset}-{weights_tag(checkpoint)}-{source_digest()}.onnx"


def ensure_export(folder: Path, arch: str, mode: str = "grid_sample", opset: int = DEFAULT_OPSET,
                  checkpoint: str | Path | None = None, log=print) -> Path:
    """The cached export of ``arch`` (dynamic batch, verified against torch), exporting it if missing."""
    out = export_path(folder, arch, mode, opset, checkpoint)
    if out.is_file():
        return out
    try:
        from export import export_onnx
    except ImportError as exc:          # torch, onnx or onnxscript missing (or failing to load)
        raise BenchError(NEEDS_TORCH.format(what=f"{arch} ({mode})", folder=folder) + f" ({exc})") from None
    with written_atomically(out) as tmp:
        result = export_onnx(arch, tmp, checkpoint=checkpoint, random_init=checkpoint is None, msda=mode,
                             opset=opset, verify=True)
    log(f"  exported {arch} ({mode}) in {result.seconds:.0f} s, max abs diff vs torch {result.max_abs_diff:.1e}")
    _prune(out)
    return out


def _prune(current: Path) -> None:
    """Delete exports of the same arch/mode/opset/weights made from older sources (and their variants)."""
    prefix = current.name.rsplit("-", 1)[0] + "-"
    for old in current.parent.glob(prefix + "*.onnx"):
        if not old.name.startswith(current.stem):
            old.unlink(missing_ok=True)


def derived_path(source: Path, variant: str) -> Path:
    """Where the ``variant`` (``int8``, ``fp16``) of an exported file is cached."""
    return source.with_name(f"{source.stem}.{variant}.onnx")


def ensure_int8(source: Path, log=print) -> Path:
    """Dynamic INT8 quantisation of the MatMul weights (activations quantised per call), cached.

    Only MatMul nodes are quantised: the convolutions, GridSample and MSDeformAttn
    stay fp32, as do the sampling-offset and attention-weight projections feeding the
    deformable sampling (small errors there move the sampling points) — the
    low-risk recipe of onnx-export.md §5.
    """
    out = derived_path(source, "int8")
    if out.is_file():
        return out
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    model = onnx.load(str(source))
    producers = {out: n for n in model.graph.node for out in n.output}
    exclude = [n.name for n in model.graph.node if n.op_type == "MatMul" and _feeds_sampling(n, producers)]
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)          # the quantiser logs a pre-processing hint at WARNING
    try:
        with written_atomically(out) as tmp:
            quantize_dynamic(str(source), str(tmp), weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul"],
                             nodes_to_exclude=exclude, extra_options={"DefaultTensorType": onnx.TensorProto.FLOAT})
    finally:
        root.setLevel(level)
    log(f"  quantised {source.name} (INT8, {len(exclude)} sampling MatMuls kept fp32)")
    return out


def _feeds_sampling(node, producers: dict) -> bool:
    """Whether a MatMul is a sampling-offset or attention-weight projection.

    Known by its torch module scope or by the parameter its weight comes from
    (followed back through a few Transpose/Mul nodes, as a folded weight is built);
    ``producers`` maps each tensor name to the node that makes it.
    """
    scope = " ".join(p.value for p in node.metadata_props if p.key == "namespace") + " " + node.name
    names, frontier = [], [node.input[1]]
    for _ in range(4):
        names += frontier
        frontier = [i for name in frontier if name in producers for i in producers[name].input]
    text = scope + " " + " ".join(names)
    return ".sampling_offsets" in text or ".attention_weights" in text


def ensure_fp16(source: Path, log=print) -> Path:
    """FP16 weights and activations, fp32 inputs/outputs; GridSample, MSDeformAttn and Softmax kept fp32."""
    out = derived_path(source, "fp16")
    if out.is_file():
        return out
    import onnx
    from onnxruntime.transformers.float16 import DEFAULT_OP_BLOCK_LIST, convert_float_to_float16

    from runtime.constants import MSDA_OP

    model = onnx.load(str(source))
    block = sorted(set(DEFAULT_OP_BLOCK_LIST) | {"GridSample", "Softmax", MSDA_OP})
    half = convert_float_to_float16(model, keep_io_types=True, op_block_list=block, disable_shape_infer=False)
    with written_atomically(out) as tmp:
        onnx.save_model(half, str(tmp))
    log(f"  converted {source.name} to FP16")
    return out
