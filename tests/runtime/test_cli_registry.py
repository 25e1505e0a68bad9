"""The CLI's subcommands come from the packages that declare them (entry-point group sofi_edge.commands)."""
from __future__ import annotations

import subprocess
import sys

from runtime.cli import main as cli
from runtime.cli import registry
from tests.support import REPO


def test_each_package_declares_its_own_commands():
    found = {c.name: c for c in registry.commands()}
    assert set(found) == {"calibrate", "eval", "synth", "export", "convert", "bench"}
    owners = {name: c.target.split(".")[0] for name, c in found.items()}
    assert owners == {"calibrate": "runtime", "eval": "runtime", "synth": "runtime", "export": "export",
                      "convert": "export", "bench": "benchmarks"}
    assert {name: c.extra for name, c in found.items() if c.extra} == {"export": "export", "convert": "export",
                                                                       "bench": "export"}


def test_extras_name_their_distributions():
    assert registry.extra_requirements("export") == ["torch", "onnx", "onnxscript"]
    assert registry.missing_requirements("test") == []            # this run has the test extra
    assert registry._parse("export.cli_export:register [export]") == ("export.cli_export:register", "export")
    assert registry._parse("runtime.cli.calibrate:register") == ("runtime.cli.calibrate:register", "")


def test_help_lists_every_declared_command():
    res = subprocess.run([sys.executable, "-m", "runtime.cli", "--help"], capture_output=True, text=True,
                         cwd=REPO, timeout=120)
    assert res.returncode == 0, res.stderr
    for name in ("calibrate", "export", "bench", "eval", "synth", "convert"):
        assert f"    {name}" in res.stdout
    parser = cli.build_parser()
    assert parser.parse_args(["synth", "--out", "x", "--n", "1"]).command == "synth"
