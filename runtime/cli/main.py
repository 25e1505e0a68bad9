"""The ``sofi-edge`` command line.

The subcommands are contributed by the packages that own them through the entry-point
group ``sofi_edge.commands`` (``runtime.cli.registry``); each one's ``register(subparsers)``
adds its parser and sets ``func`` to a callable taking the parsed args and returning an
exit status. A command whose package or extra is not installed still appears in
``--help``, saying what to install.
"""
from __future__ import annotations

import argparse
import os
import sys

# OpenCV's and FFmpeg's own log lines ("[ WARN:0@0.2] global cap.cpp:212 open VIDEOIO…", "moov atom not
# found") would stand beside the one-line message each bad input gets; set before cv2 is first imported,
# and only where not set already (OPENCV_LOG_LEVEL=INFO brings them back for a bug report).
os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

from runtime.cli.common import attach_pair_values, error_exit  # noqa: E402
from runtime.cli.registry import Command, commands, missing_requirements  # noqa: E402

_INSTALL = "pip install 'sofi-edge[{extra}]'"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sofi-edge",
        description="Single-image camera calibration (SOFI, CTRL-C, MSCC) on onnxruntime.",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    notes = []
    for command in commands():
        try:
            register = command.load()
        except ModuleNotFoundError as exc:
            if command.target.startswith("runtime."):
                raise  # the runtime's own commands must always load; a broken import is a bug
            _register_unavailable(sub, command, exc)
            notes.append(f"  {command.name}: {_why(command, exc)}")
            continue
        register(sub)
        if command.extra and missing_requirements(command.extra):
            notes.append(f"  {command.name}: needs the '{command.extra}' extra ({_INSTALL.format(extra=command.extra)})")
    if notes:
        parser.epilog = "not usable in this install:\n" + "\n".join(notes)
    return parser


def _why(command: Command, exc: ImportError) -> str:
    install = _INSTALL.format(extra=command.extra) if command.extra else "pip install -e . from a source checkout"
    return f"not installed ({exc}); {install}"


def _register_unavailable(sub: argparse._SubParsersAction, command: Command, exc: ImportError) -> None:
    """A placeholder for a command whose package (or its extra, e.g. torch) is not installed."""
    why = _why(command, exc)
    p = sub.add_parser(command.name, help=f"(unavailable: {why})", add_help=False)
    p.add_argument("rest", nargs=argparse.REMAINDER)

    def unavailable(_args: argparse.Namespace) -> int:
        return error_exit(f"sofi-edge {command.name}", f"this command is {why}")

    p.set_defaults(func=unavailable)


def main(argv: list[str] | None = None) -> int:
    if sys.stdout is None:                         # started with stdout closed (>&-): every result would vanish
        if sys.stderr is not None:
            print("sofi-edge: standard output is closed; the results would be lost (redirect it to a file or "
                  "/dev/null instead)", file=sys.stderr)
        return 2
    parser = build_parser()
    args = parser.parse_args(attach_pair_values(sys.argv[1:] if argv is None else list(argv)))
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:                      # outside a batch's own handler (loading, walking folders)
        print(f"sofi-edge {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (`sofi-edge calibrate … | head`): stop quietly, as Unix tools do.
        # stdout is pointed at /dev/null so the interpreter's final flush cannot raise again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141  # 128 + SIGPIPE, the status a shell reports for such a pipeline stage


if __name__ == "__main__":
    sys.exit(main())
