"""Export SOFI / CTRL-C / MSCC to one self-describing ONNX file, and verify it in onnxruntime."""
from __future__ import annotations

import contextlib
import logging
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import torch
from torch import nn

from custom_ops import msda as msda_op
from runtime.constants import DEFAULT_OPSET, IMAGENET_MEAN, IMAGENET_STD, INPUT_SIZE, MSDA_DOMAIN, NUM_LINES
from runtime.errors import SofiEdgeError
from runtime.archs import MAX_BATCH, ArchSpec, get_arch
from runtime.pipeline.metadata import ModelSpec
from runtime.pipeline.session import open_session
from runtime.provenance import file_sha256, package_version

from .build import build_model
from .checkpoint import load_checkpoint
from .models.msda import CORES, MSDeformAttn
from .output_file import check_output_path, temporary_path
from .sample_input import sample_inputs

OPSET_RANGE = (18, 23)          # torch's exporter emits >= 18; ORT 1.32 runs up to 23
VERIFY_TOL = 1e-4


class ExportError(SofiEdgeError):
    """The export could not be made or failed verification."""


@dataclass
class ExportResult:
    path: Path
    spec: ModelSpec
    seconds: float
    max_abs_diff: float | None


class ExportWrapper(nn.Module):
    """Positional inputs in the declared order → a flat tuple of outputs (final, then aux layers)."""

    def __init__(self, model: nn.Module, cfg: ArchSpec, aux: bool) -> None:
        super().__init__()
        self.model, self.cfg, self.aux = model, cfg, aux

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.model(*inputs, aux=self.aux)
        flat = [out[k] for k in self.cfg.output_keys]
        if self.aux:
            flat += [layer[k] for layer in out["aux_outputs"] for k in self.cfg.output_keys]
        return tuple(flat)


def output_names(cfg: ArchSpec, aux: bool) -> list[str]:
    return list(cfg.output_names(aux))


@contextlib.contextmanager
def _quiet_exporter():
    """torch.onnx and onnxscript log routine notes (skipped folds, torchvision absent) at WARNING."""
    loggers = [logging.getLogger(n) for n in ("torch.onnx", "onnxscript", "torch.export", "torch._dynamo")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


def _check_args(arch: str, checkpoint, random_init: bool, msda: str, opset: int, out: Path,
                batch: int | None = None) -> ArchSpec:
    cfg = get_arch(arch)
    if checkpoint is None and not random_init:
        raise ExportError("no weights given: pass --checkpoint PATH, or --random-init to export random weights "
                          "(only good for speed measurements; the file is marked as such).")
    if checkpoint is not None and random_init:
        raise ExportError("--checkpoint and --random-init exclude each other.")
    if msda not in CORES:
        raise ExportError(f"unknown --msda {msda!r}; choose grid_sample or custom.")
    if not (OPSET_RANGE[0] <= opset <= OPSET_RANGE[1]):
        raise ExportError(f"opset {opset} is not supported: choose {OPSET_RANGE[0]}–{OPSET_RANGE[1]} "
                          f"(default {DEFAULT_OPSET}; GridSample needs >= 16 and torch's exporter emits >= 18).")
    if batch is not None and (isinstance(batch, bool) or not isinstance(batch, int) or not 1 <= batch <= MAX_BATCH):
        raise ExportError(f"--batch must be 1 to {MAX_BATCH} (or left out for a dynamic batch), got {batch!r}.")
    check_output_path(out, (checkpoint,), ExportError)
    return cfg


def prepare_model(arch: str, checkpoint=None, trust_pickle: bool = False, msda: str = "grid_sample",
                  seed: int = 0) -> nn.Module:
    """The eval-mode model with its weights, deformable attention set to ``msda``."""
    torch.manual_seed(seed)
    model = build_model(arch)
    if checkpoint is not None:
        load_checkpoint(model, checkpoint, trust_pickle=trust_pickle)
    for module in model.modules():
        if isinstance(module, MSDeformAttn):
            module.core = msda
    return model


def export_onnx(arch: str, out_path: str | Path, *, checkpoint: str | Path | None = None,
                random_init: bool = False, msda: str = "grid_sample", opset: int = DEFAULT_OPSET,
                aux: bool = False, batch: int | None = None, verify: bool = True,
                trust_pickle: bool = False) -> ExportResult:
    """Export ``arch`` to ``out_path`` (weights inside the file) and, by default, verify it.

    ``batch`` None gives a dynamic batch dimension; an int fixes it.
    """
    out = Path(out_path)
    cfg = _check_args(arch, checkpoint, random_init, msda, opset, out, batch)
    start = time.perf_counter()
    model = prepare_model(arch, checkpoint, trust_pickle, msda)
    wrapper = ExportWrapper(model, cfg, aux).eval()
    example = sample_inputs(cfg.input_names, batch=batch or 2)
    args = tuple(torch.from_numpy(example[k]) for k in cfg.input_names)
    dynamic = None
    if batch is None:
        dim = torch.export.Dim("batch", min=1, max=MAX_BATCH)
        dynamic = (tuple({0: dim} for _ in cfg.input_names),)     # one entry: the *inputs tuple
    names = output_names(cfg, aux)
    with _quiet_exporter(), torch.no_grad():
        program = torch.onnx.export(wrapper, args, dynamo=True, opset_version=opset, external_data=False,
                                    input_names=list(cfg.input_names), output_names=names,
                                    dynamic_shapes=dynamic, verbose=False, report=False)
    proto = program.model_proto
    if msda == "custom" and cfg.has_msda and not any(o.domain == MSDA_DOMAIN for o in proto.opset_import):
        proto.opset_import.append(onnx.helper.make_opsetid(MSDA_DOMAIN, msda_op.OP_VERSION))
    spec = ModelSpec(
        arch=arch, inputs=cfg.input_names, outputs=tuple(names), input_size=INPUT_SIZE,
        mean=IMAGENET_MEAN, std=IMAGENET_STD, num_lines=NUM_LINES,
        msda=msda if cfg.has_msda else "none", opset=opset, exporter_version=package_version(),
        checkpoint_sha256=file_sha256(checkpoint) if checkpoint is not None else "",
        random_weights=checkpoint is None, aux_layers=cfg.num_aux if aux else 0,
        output_semantics=cfg.semantics)
    del proto.metadata_props[:]
    for key, value in spec.to_props().items():
        proto.metadata_props.add(key=key, value=value)
    proto.producer_name, proto.producer_version = "sofi-edge", spec.exporter_version
    _check_graph(proto, cfg)
    # Verified from memory first (the longest, most memory-hungry step, where a run is likeliest to be
    # killed), then written under a temporary name beside ``out`` and renamed: a failed or killed export
    # never leaves an unverified file at ``out``, nor clobbers a good one already there.
    data = proto.SerializeToString()
    diff = verify_export(data, model, cfg, aux, label=out, batch=batch or 1) if verify else None
    tmp = temporary_path(out)
    try:
        try:
            with open(tmp, "xb") as fh:
                fh.write(data)
            os.replace(tmp, out)
        except OSError as exc:
            raise ExportError(f"cannot write {out}: {exc.strerror or exc}") from None
    finally:
        with contextlib.suppress(OSError):       # never mask the error that brought us here
            tmp.unlink(missing_ok=True)
    return ExportResult(out, spec, time.perf_counter() - start, diff)


def _check_graph(proto: onnx.ModelProto, cfg: ArchSpec) -> None:
    onnx.checker.check_model(proto)
    used = {name for node in proto.graph.node for name in node.input}
    for sub in (a.g for node in proto.graph.node for a in node.attribute if a.g.node):
        used |= {name for node in sub.node for name in node.input}
    dead = [i.name for i in proto.graph.input if i.name not in used]
    if dead:
        raise ExportError(f"exported graph has unused inputs {dead}; this is a bug in sofi-edge's exporter.")


def verify_export(model_file: Path | bytes, model: nn.Module, cfg: ArchSpec, aux: bool, seed: int = 7,
                  tol: float = VERIFY_TOL, label: str | Path | None = None, batch: int = 1) -> float:
    """Run the ONNX model (a file, or its serialised bytes) in onnxruntime and the torch model on a fresh
    input of ``batch`` images (a fixed-batch export takes only its own); fail beyond ``tol`` max abs (or on
    NaN). ``label`` names the file in the error (default ``model_file``)."""
    # The runtime's own factory: the same providers, fusions and custom-op library as users' sessions,
    # so the graph verified is the graph that runs.
    sess = open_session(model_file, providers="cpu")
    feeds = sample_inputs(cfg.input_names, batch=batch, seed=seed)
    got = sess.run(None, feeds)
    for m in model.modules():              # torch reference always uses the grid_sample core
        if isinstance(m, MSDeformAttn):
            m.core = "grid_sample"
    with torch.no_grad():
        want = ExportWrapper(model, cfg, aux)(*(torch.from_numpy(feeds[k]) for k in cfg.input_names))
    worst = max(float(np.abs(g - w.numpy()).max()) for g, w in zip(got, want))
    if not worst <= tol:
        raise ExportError(f"verification failed: onnxruntime differs from torch by {worst:.3g} (> {tol}) on "
                          f"the verification input; the export of {label or 'the model'} is not trustworthy, "
                          "so it was not written.")
    return worst
