"""Session-wide fixtures shared by the test modules."""
from __future__ import annotations

import pytest

from official_fixtures import load_case, save_official_checkpoint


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
