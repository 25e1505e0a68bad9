"""Where the ``sofi-edge`` subcommands come from: the entry-point group ``sofi_edge.commands``.

Each package contributes its own commands in ``pyproject.toml`` (``calibrate``, ``eval``
and ``synth`` from ``runtime``, ``export`` and ``convert`` from ``export``, ``bench`` from
``benchmarks``), so the runtime names no other package: it loads whatever is declared.
An entry point is ``"module:register [extra]"``: ``register(subparsers)`` adds the parser,
and the optional extra names what the command needs beyond the runtime.

In a source checkout that is not installed there is no package metadata; the same table
is then read from the checkout's ``pyproject.toml``, so both routes see one declaration.
"""
from __future__ import annotations

import importlib
import importlib.metadata as md
import re
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

GROUP = "sofi_edge.commands"
DISTRIBUTION = "sofi-edge"
_PYPROJECT = Path(__file__).resolve().parents[2] / "pyproject.toml"


@dataclass(frozen=True)
class Command:
    """One declared subcommand: its name, ``module:function`` and the extra it needs (or "")."""

    name: str
    target: str
    extra: str = ""

    def load(self) -> Callable:
        module, _, attr = self.target.partition(":")
        return getattr(importlib.import_module(module), attr)


def _parse(value: str) -> tuple[str, str]:
    """``"pkg.mod:func [extra]"`` → ``("pkg.mod:func", "extra")``."""
    match = re.fullmatch(r"\s*([\w.]+:[\w.]+)\s*(?:\[\s*([\w-]+)\s*\])?\s*", value)
    if not match:
        return value.strip(), ""
    return match.group(1), match.group(2) or ""


def _from_metadata() -> list[Command] | None:
    try:
        md.distribution(DISTRIBUTION)
    except md.PackageNotFoundError:
        return None
    return [Command(ep.name, *_parse(ep.value)) for ep in md.entry_points(group=GROUP)]


def _pyproject() -> dict:
    try:
        return tomllib.loads(_PYPROJECT.read_text())
    except (OSError, ValueError):
        return {}


def _from_pyproject() -> list[Command]:
    table = _pyproject().get("project", {}).get("entry-points", {}).get(GROUP, {})
    return [Command(name, *_parse(value)) for name, value in table.items()]


def commands() -> list[Command]:
    """The declared subcommands: the installed package's entry points, else the checkout's pyproject.toml."""
    found = _from_metadata()
    return found if found else _from_pyproject()


def _requirement_name(requirement: str) -> str:
    return re.split(r"[\s;<>=!~\[(]", requirement.strip(), maxsplit=1)[0]


def extra_requirements(extra: str) -> list[str]:
    """The distribution names an extra of sofi-edge brings (from the metadata, else pyproject.toml)."""
    try:
        requires = md.distribution(DISTRIBUTION).requires or []
        wanted = re.compile(rf"""extra\s*==\s*["']{re.escape(extra)}["']""")
        return [_requirement_name(r) for r in requires if wanted.search(r)]
    except md.PackageNotFoundError:
        table = _pyproject().get("project", {}).get("optional-dependencies", {})
        return [_requirement_name(r) for r in table.get(extra, [])]


def missing_requirements(extra: str) -> list[str]:
    """Those of ``extra``'s distributions that are not installed here."""
    missing = []
    for name in extra_requirements(extra):
        try:
            md.distribution(name)
        except md.PackageNotFoundError:
            missing.append(name)
    return missing
