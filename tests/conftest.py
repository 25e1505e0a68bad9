"""Session-wide fixtures shared by the test modules, and the rule on skips.

Skips: a plain ``pip install -e '.[test]'`` (no torch) skips the tests that need the
``export`` extra, saying so. CI (``.ci/run``) sets ``SOFI_EDGE_NO_SKIP=1``: then any skip
is a failure, except a test marked ``gpu`` (it needs a GPU or its CUDA toolchain).
"""
from __future__ import annotations

import os

import pytest

from tests.support.official_fixtures import load_case, save_official_checkpoint

NO_SKIP_ENV = "SOFI_EDGE_NO_SKIP"
NEEDS_TORCH = "needs PyTorch: install the export extra, pip install -e '.[export,test]'"


def _no_skip() -> bool:
    return os.environ.get(NO_SKIP_ENV, "") not in ("", "0")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Under ``SOFI_EDGE_NO_SKIP``, a skipped test that is not marked ``gpu`` fails, with the skip's reason."""
    outcome = yield
    report = outcome.get_result()
    if _no_skip() and report.skipped and not hasattr(report, "wasxfail") and item.get_closest_marker("gpu") is None:
        report.outcome = "failed"
        report.longrepr = f"skipped under {NO_SKIP_ENV}=1 (only tests marked gpu may skip): {report.longrepr}"


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    """Under ``SOFI_EDGE_NO_SKIP``, a module skipped at import (e.g. torch missing) fails the run."""
    outcome = yield
    report = outcome.get_result()
    if _no_skip() and report.skipped:
        report.outcome = "failed"
        report.longrepr = f"module skipped under {NO_SKIP_ENV}=1: {report.longrepr}"


@pytest.fixture(scope="session")
def msda_library():
    """The native MSDeformAttn library, built (or found in the build cache) once."""
    from custom_ops.build import build_msda
    return build_msda()


@pytest.fixture(scope="session")
def exported(tmp_path_factory, msda_library):
    """``exported(arch, mode, case)`` → ExportResult of that fixture case's weights, with aux outputs.

    Exports are the slow part of the suite (20–40 s each), so each is made once per session.
    """
    pytest.importorskip("torch", reason=NEEDS_TORCH)
    from export import export_onnx

    folder = tmp_path_factory.mktemp("exports")
    cache: dict[tuple[str, str, str], object] = {}

    def get(arch: str, mode: str, case_name: str):
        key = (arch, mode, case_name)
        if key not in cache:
            seed = int(load_case(arch, case_name)["weights_seed"])
            ckpt = folder / f"{arch}_{seed}.pth"
            if not ckpt.exists():
                save_official_checkpoint(arch, seed, ckpt)
            cache[key] = export_onnx(arch, folder / f"{arch}_{mode}_{case_name}.onnx", checkpoint=ckpt,
                                     msda=mode, aux=True, verify=False)
        return cache[key]
    return get


@pytest.fixture(scope="session")
def openvino_extension():
    """The MSDeformAttn OpenVINO extension, built (or found in the build cache) once; needs openvino."""
    from custom_ops.build import build_msda_openvino
    return build_msda_openvino()
