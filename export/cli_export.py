"""``sofi-edge export``: PyTorch checkpoint → self-describing ONNX (needs the ``export`` extra)."""
from __future__ import annotations

import argparse
import os

from runtime.archs import ARCHS, aux_name, get_arch
from runtime.constants import DEFAULT_OPSET
from runtime.cli.common import error_exit
from runtime.errors import SofiEdgeError

NEEDS_TORCH = ("sofi-edge {cmd} needs PyTorch and onnx: install the export extra, "
               "pip install 'sofi-edge[export]' (torch==2.13.0).")


def import_export(cmd: str):
    """The torch-side package, or a clear error if this is a runtime-only install."""
    try:
        import export
        import export.build  # noqa: F401 - the torch import, which a runtime-only install lacks
        if cmd == "export":              # the ONNX side loads lazily; a torch-only install lacks it
            import export.onnx_export  # noqa: F401
            import onnxscript  # noqa: F401 - torch's exporter imports it on the first export
    except ImportError as exc:
        if exc.name in ("torch", "onnx", "onnxscript"):
            raise SofiEdgeError(NEEDS_TORCH.format(cmd=cmd)) from None
        raise
    return export


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export SOFI / CTRL-C / MSCC to ONNX",
                       description="Export a model to one ONNX file (weights inside, metadata for the runtime).")
    p.add_argument("--arch", required=True, choices=ARCHS)
    weights = p.add_mutually_exclusive_group(required=True)
    weights.add_argument("--checkpoint", help="official checkpoint (.pth) or converted .npz")
    weights.add_argument("--random-init", action="store_true",
                         help="random weights (speed measurements only; marked in the metadata)")
    p.add_argument("--out", required=True, help="output .onnx path")
    p.add_argument("--msda", default="grid_sample", choices=("grid_sample", "custom"),
                   help="deformable attention as standard GridSample ops, or one sofi_edge::MSDeformAttn node")
    p.add_argument("--opset", type=int, default=DEFAULT_OPSET)
    p.add_argument("--aux", action="store_true",
                   help=f"also output the heads of every decoder layer before the last as {aux_name('KEY', 'I')} (I from 0)")
    p.add_argument("--batch", type=int, default=None, help="fixed batch size (default: dynamic)")
    p.add_argument("--no-verify", dest="verify", action="store_false",
                   help="skip the onnxruntime-vs-torch check (max abs diff <= 1e-4)")
    p.add_argument("--trust-checkpoint", action="store_true",
                   help="allow full unpickling of a checkpoint you trust (e.g. CTRL-C's yacs config)")
    p.set_defaults(func=run)


def untrusted_pickle_flag(trust: bool, checkpoint: str | None) -> str | None:
    """Why ``--trust-checkpoint`` would not be read (no checkpoint, or a pickle-free .npz), or None."""
    if trust and (checkpoint is None or str(checkpoint).endswith(".npz")):
        return ("--trust-checkpoint allows unpickling a .pth checkpoint; "
                + ("--random-init reads none" if checkpoint is None else "a .npz holds no pickle"))
    return None


def run(args: argparse.Namespace) -> int:
    spec = get_arch(args.arch)
    if args.msda == "custom" and not spec.has_msda:        # accepted, and the file said msda=none
        return error_exit("sofi-edge export", f"--msda custom emits SOFI's deformable attention as one node; "
                                              f"{spec.display} has none (leave --msda out)")
    if (why := untrusted_pickle_flag(args.trust_checkpoint, args.checkpoint)) is not None:
        return error_exit("sofi-edge export", why)
    replacing = os.path.lexists(args.out)
    try:
        export = import_export("export")
        result = export.export_onnx(
            args.arch, args.out, checkpoint=args.checkpoint, random_init=args.random_init, msda=args.msda,
            opset=args.opset, aux=args.aux, batch=args.batch, verify=args.verify,
            trust_pickle=args.trust_checkpoint)
    except SofiEdgeError as exc:
        return error_exit("sofi-edge export", exc)
    size_mb = result.path.stat().st_size / 2**20
    check = "not verified" if result.max_abs_diff is None else f"verified, max abs diff {result.max_abs_diff:.2e}"
    weights = "RANDOM weights" if result.spec.random_weights else f"checkpoint sha256 {result.spec.checkpoint_sha256[:12]}"
    print(f"wrote {result.path} ({size_mb:.1f} MiB, {result.spec.arch}, msda={result.spec.msda}, "
          f"opset {result.spec.opset}, {weights}) in {result.seconds:.1f} s; {check}"
          + ("; it replaced the file that was there" if replacing else ""))
    return 0
