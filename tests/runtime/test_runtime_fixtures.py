"""End to end on the official fixtures: exported model + Calibrator = the official outputs to 1e-4.

The fixtures used the Google Street View loader (``resize`` protocol) and the 512
longest segments, which are the Calibrator's ``protocol="resize"`` and default
selection; their segments are passed in, so the line detector is not involved.
The exports are shared with test_export.py (conftest.py); SOFI's uses the custom MSDeformAttn
node, so the Calibrator's automatic registration of the custom-op library is covered. Every
case runs on onnxruntime and on OpenVINO (SOFI in both MSDA modes there: the custom node
through the msda_openvino extension, and the GridSample decomposition).
"""
from __future__ import annotations

import numpy as np
import pytest

from runtime import Calibrator, decode_outputs
from runtime.pipeline.engines.choice import openvino_installed

from tests.support.official_fixtures import expected_outputs, load_case

CASES = [("sofi", "street", "custom"), ("ctrlc", "mosaic", "grid_sample"), ("mscc", "street", "grid_sample")]
OPENVINO_CASES = CASES + [("sofi", "street", "grid_sample")]
TOL = 1e-4
needs_openvino = pytest.mark.skipif(not openvino_installed(),
                                    reason="openvino is not installed (pip install 'sofi-edge[openvino]')")


@pytest.mark.parametrize("arch,case_name,msda", CASES, ids=[f"{a}.{c}.{m}" for a, c, m in CASES])
def test_calibrator_reproduces_the_official_outputs(exported, arch, case_name, msda):
    check_official(exported, arch, case_name, msda, "onnxruntime")


@needs_openvino
@pytest.mark.parametrize("arch,case_name,msda", OPENVINO_CASES, ids=[f"{a}.{c}.{m}" for a, c, m in OPENVINO_CASES])
def test_openvino_reproduces_the_official_outputs(exported, openvino_extension, arch, case_name, msda):
    check_official(exported, arch, case_name, msda, "openvino")


def check_official(exported, arch: str, case_name: str, msda: str, engine: str) -> None:
    """The Calibrator on ``engine`` gives the fixture case's official outputs to TOL."""
    case = load_case(arch, case_name)
    h, w = case["image_bgr"].shape[:2]
    calibrator = Calibrator(exported(arch, msda, case_name).path, protocol="resize", engine=engine)
    assert calibrator.engine == engine and calibrator.model.precision == "f32"
    assert calibrator.spec.arch == arch and calibrator.spec.msda == (msda if arch == "sofi" else "none")
    cal = calibrator.calibrate(case["image_bgr"], segments=case["lsd_segments_px"])
    np.testing.assert_array_equal(cal.segments, case["selected_segments_px"])
    want = {k: v[0] for k, v in expected_outputs(case).items() if "_aux" not in k}
    assert set(want) <= set(cal.raw)
    for key, value in want.items():
        np.testing.assert_allclose(cal.raw[key], value, rtol=0, atol=TOL, err_msg=key)
    # The camera is the decoding of exactly these outputs.
    again = decode_outputs(arch, cal.raw, w, h, protocol="resize", segments=cal.segments)
    np.testing.assert_array_equal(again.up, cal.up)
    np.testing.assert_array_equal(again.line_class, cal.line_class)
    assert again.focal_px == cal.focal_px and len(cal.line_class) == len(case["selected_segments_px"])


@needs_openvino
def test_auto_picks_the_engine_the_measurements_found_faster_for_each_export(exported, openvino_extension):
    # OpenVINO was the faster CPU engine for every graph but SOFI's custom-op export off Intel CPUs (AMD EPYC:
    # 0.84x in two runs; an Intel Xeon: 1.12-1.19x), docs/engines.md.
    from runtime.pipeline.engines.choice import INTEL, cpu_vendor, custom_op_graph, slower_on_openvino

    custom, plain = exported("sofi", "custom", "street").path, exported("sofi", "grid_sample", "street").path
    assert custom_op_graph(custom) and not custom_op_graph(plain)
    assert slower_on_openvino(custom, "AuthenticAMD") and slower_on_openvino(custom, "")
    assert not slower_on_openvino(custom, INTEL) and not slower_on_openvino(plain, "AuthenticAMD")
    want = "openvino" if cpu_vendor() == INTEL else "onnxruntime"
    auto = Calibrator(custom, threads=1)
    assert auto.engine == want and ("not Intel's" in auto.engine_reason) == (want == "onnxruntime")
    assert Calibrator(plain, threads=1).engine == "openvino"
