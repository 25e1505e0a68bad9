"""``sofi-edge convert``: a checkpoint → a pickle-free ``.npz`` of tensors (needs the ``export`` extra)."""
from __future__ import annotations

import argparse
import os

from export.cli_export import import_export, untrusted_pickle_flag
from runtime.cli.common import error_exit
from runtime.errors import SofiEdgeError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("convert", help="convert a checkpoint to a pickle-free .npz",
                       description="Rewrite an official checkpoint as a .npz of float32 tensors (no pickle).")
    p.add_argument("checkpoint")
    p.add_argument("out", help="output .npz")
    p.add_argument("--trust-checkpoint", action="store_true",
                   help="allow full unpickling (needed for files that pickle their training config)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if (why := untrusted_pickle_flag(args.trust_checkpoint, args.checkpoint)) is not None:
        return error_exit("sofi-edge convert", why)
    replacing = os.path.lexists(args.out)
    try:
        export = import_export("convert")
        path = export.convert_checkpoint(args.checkpoint, args.out, trust_pickle=args.trust_checkpoint)
    except SofiEdgeError as exc:
        return error_exit("sofi-edge convert", exc)
    print(f"wrote {path}" + ("; it replaced the file that was there" if replacing else ""))
    return 0
