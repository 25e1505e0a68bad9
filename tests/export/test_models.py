"""The PyTorch models against the official code's outputs, layer by layer (issue: foundation)."""
from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch", reason="needs PyTorch: install the export extra, pip install -e '.[export,test]'")
import torch  # noqa: E402

import export  # noqa: E402
from tests.support.official_fixtures import ARCHS, CASES, key_spec, load_case, save_official_checkpoint  # noqa: E402

TOL = 1e-4


@pytest.mark.parametrize("arch", ARCHS)
def test_state_dict_keys_and_shapes_are_official(arch):
    sd = export.build_model(arch).state_dict()
    spec = key_spec(arch)
    assert list(sd) == [item["key"] for item in spec]
    assert [list(v.shape) for v in sd.values()] == [item["shape"] for item in spec]


@pytest.mark.parametrize("arch", ARCHS)
def test_ties_are_one_parameter(arch):
    model = export.build_model(arch)
    sd = model.state_dict(keep_vars=True)
    for item in key_spec(arch):
        if item["tie"]:
            assert sd[item["key"]] is sd[item["tie"]], item["key"]
    unique = {id(p) for p in model.parameters()}
    assert len(unique) == len(list(model.parameters()))


@pytest.mark.parametrize("arch", ARCHS)
def test_models_are_built_from_the_spec_dims(arch):
    # The sizes are declared once (runtime/archs.py); a model of other dims follows them everywhere.
    from dataclasses import replace

    from export.build import _CLASSES
    from runtime.archs import get_arch

    spec = get_arch(arch)
    dims = replace(spec.dims, hidden=32, heads=4, layers=2, ffn=48)
    model = _CLASSES[arch](dims).eval()
    sd = model.state_dict()
    transformer = model.transformer
    assert len(transformer.decoder.layers) == len(transformer.encoder.layers) == 2
    assert sd["query_embed.weight" if arch != "mscc" else "ctrlc.query_embed.weight"].shape[-1] == 32 * (
        2 if arch == "sofi" else 1)
    assert transformer.decoder.layers[0].linear1.weight.shape == (48, 32)
    heads = {"pred_zvp": "zvp_embed", "pred_fovy": "fovy_embed", "pred_hl": "hl_embed"}
    for out in spec.outputs[:3]:
        key = heads[out.name] + (".0" if arch == "sofi" else "") + ".weight"
        assert sd[key].shape == (out.shape[-1], 32)
    if arch == "sofi":
        assert transformer.encoder.layers[0].self_attn.n_points == spec.dims.enc_points == 32
        assert transformer.decoder.layers[0].cross_attn.n_points == spec.dims.dec_points == 8
    n = 4
    inputs = {"image": torch.zeros(1, 3, 512, 512), "lines": torch.zeros(1, n, 3), "line_mask": torch.ones(1, n, 1),
              "segs": torch.zeros(1, n, 4)}
    with torch.no_grad():
        out = model(*(inputs[name] for name in spec.input_names), aux=True)
    assert len(out["aux_outputs"]) == dims.layers - 1 and spec.num_aux == spec.dims.layers - 1 == 5
    assert {k: tuple(v.shape) for k, v in out.items() if k != "aux_outputs"} == {
        t.name: (1, *(n if d == 512 else d for d in t.shape[1:])) for t in spec.outputs}


def test_resnet50_parameter_count_matches_torchvision():
    from export.models.backbone import Backbone
    body = Backbone(("layer4",))[0].body
    # torchvision resnet50 has 25,557,032 parameters, of which fc is 2048·1000+1000 and
    # batch norms hold 53,120 affine values; ours keeps BN as buffers and has no fc.
    convs = sum(p.numel() for p in body.parameters())
    bn_affine = sum(b.numel() for n, b in body.named_buffers() if n.endswith(("weight", "bias")))
    assert convs + bn_affine + 2048 * 1000 + 1000 == 25_557_032


def _run_case(arch: str, case_name: str, tmp_path):
    case = load_case(arch, case_name)
    ckpt = save_official_checkpoint(arch, int(case["weights_seed"]), tmp_path / f"{arch}.pth")
    model = export.load_checkpoint(export.build_model(arch), ckpt)
    captured = {}
    modules = dict(model.named_modules())
    for key in case:
        if key.startswith("inter."):
            name = key[len("inter."):]
            modules[name].register_forward_hook(lambda m, i, o, name=name: captured.__setitem__(name, o))
    args = [torch.from_numpy(case[k]) for k in ("input_image", "input_lines", "input_line_mask")]
    if arch == "sofi":
        args.append(torch.from_numpy(case["input_segs"]))
    with torch.no_grad():
        out = model(*args, aux=True)
    return case, out, captured


@pytest.mark.parametrize("case_name", CASES)
@pytest.mark.parametrize("arch", ARCHS)
def test_matches_official_outputs(arch, case_name, tmp_path):
    case, out, captured = _run_case(arch, case_name, tmp_path)
    checked = 0
    for key, want in case.items():
        parts = key.split(".")
        if parts[0] == "out" and len(parts) == 2:
            got = out[parts[1]]
        elif parts[0] == "out":
            got = out["aux_outputs"][int(parts[1][3:])][parts[2]]
        elif parts[0] == "inter":
            got = captured[key[len("inter."):]]
            if tuple(got.shape) != want.shape:        # official DETR memory is sequence-first
                got = got.transpose(0, 1)
        else:
            continue
        diff = float(np.abs(got.numpy() - want).max())
        assert diff <= TOL, f"{arch}.{case_name} {key}: max abs diff {diff:.3g}"
        checked += 1
    assert len(out["aux_outputs"]) == 5
    assert checked == 30 + sum(k.startswith("inter.") for k in case)


def test_sofi_sampling_points_follow_segments():
    """The 16 points per segment are computed from the input, not frozen: p_a … p_b evenly."""
    from export.models.lines import segment_sample_grid
    segs = torch.tensor([[[-1.0, -0.5, 1.0, 0.25], [0.2, 0.2, 0.2, 0.2]]])
    grid = segment_sample_grid(segs)
    assert grid.shape == (1, 2, 16, 2)
    np.testing.assert_allclose(grid[0, 0, 0].numpy(), [-1.0, -0.5])
    np.testing.assert_allclose(grid[0, 0, -1].numpy(), [1.0, 0.25])
    np.testing.assert_allclose(grid[0, 0, 5].numpy(), [-1 + 2 * 5 / 15, -0.5 + 0.75 * 5 / 15], rtol=1e-6)
    assert torch.all(grid[0, 1] == 0.2)
