"""The ``sofi-edge`` command line.

Each subcommand lives in its own module (``COMMANDS``) that defines
``register(subparsers)``; it adds its parser and sets ``func`` to a callable
taking the parsed args and returning an exit status. Modules are imported
lazily by name, so a missing optional part (e.g. torch for ``export``) only
affects its own subcommand.
"""
from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS: dict[str, str] = {
    "calibrate": "runtime.cli.calibrate",
    "export": "export.cli_export",
    "bench": "benchmarks.cli",
    "eval": "runtime.cli.evaluate",
    "synth": "runtime.cli.synth",
    "convert": "export.cli_convert",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sofi-edge",
        description="Single-image camera calibration (SOFI, CTRL-C, MSCC) on onnxruntime.")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, module_name in COMMANDS.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if module_name.startswith("runtime.") or not module_name.startswith(exc.name or "?"):
                raise  # the runtime's own commands must always load; a broken import is a bug
            _register_unavailable(sub, name, exc)  # that package is not installed
            continue
        module.register(sub)
    return parser


def _register_unavailable(sub: argparse._SubParsersAction, name: str, exc: ImportError) -> None:
    """A placeholder for a command whose package (or its extra, e.g. torch) is not installed."""
    why = f"is not installed ({exc}); it comes with the source tree (pip install -e '.[export]')"
    p = sub.add_parser(name, help=f"(unavailable: {why})", add_help=False)
    p.add_argument("rest", nargs=argparse.REMAINDER)

    def unavailable(_args: argparse.Namespace) -> int:
        print(f"sofi-edge {name}: error: this command {why}", file=sys.stderr)
        return 2

    p.set_defaults(func=unavailable)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
