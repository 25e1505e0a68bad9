"""Checkpoint loading: official formats, strictness, safe unpickling, conversion (issue: foundation)."""
from __future__ import annotations

import argparse
import zipfile

import numpy as np
import pytest

pytest.importorskip("torch", reason="needs PyTorch: install the export extra, pip install -e '.[export,test]'")
import torch  # noqa: E402

import export  # noqa: E402
from export.checkpoint import CheckpointError, guess_arch, read_state_dict  # noqa: E402
from tests.support.official_fixtures import save_official_checkpoint, state_dict  # noqa: E402


class FakeCfgNode(dict):
    """Stands in for CTRL-C's pickled yacs CfgNode: a class outside the data-only allow-list."""


@pytest.fixture(scope="module")
def ctrlc_weights():
    return {k: torch.from_numpy(v) for k, v in state_dict("ctrlc", 3).items()}


def _assert_loaded(model, weights):
    sd = model.state_dict()
    for key in ("transformer.encoder.layers.0.self_attn.in_proj_weight", "backbone.0.body.conv1.weight",
                "input_line_proj.weight"):
        torch.testing.assert_close(sd[key], weights[key].float(), rtol=0, atol=0)


def test_sofi_training_file_with_args_loads_without_trust(tmp_path):
    args = argparse.Namespace(position_embedding_scale=np.float64(2 * np.pi), enc_n_points=32, lr=2e-4)
    path = save_official_checkpoint("sofi", 4, tmp_path / "sofi.pth", args=args, epoch=28,
                                    optimizer={"state": {}, "param_groups": []})
    model = export.load_checkpoint(export.build_model("sofi"), path)
    want = state_dict("sofi", 4)["transformer.level_embed"]
    np.testing.assert_array_equal(model.transformer.level_embed.detach().numpy(), want)


def test_sofi_training_file_saved_under_numpy_1_loads_without_trust(tmp_path):
    # numpy 1.x, which most released training files date from, pickles a numpy float's reconstructor as
    # numpy.core.multiarray.scalar (numpy 2: numpy._core.multiarray.scalar): the same data-only function.
    args = argparse.Namespace(position_embedding_scale=np.float64(2 * np.pi), enc_n_points=32)
    new = save_official_checkpoint("sofi", 4, tmp_path / "np2.pth", args=args)
    old = tmp_path / "np1.pth"
    with zipfile.ZipFile(new) as src, zipfile.ZipFile(old, "w", compression=zipfile.ZIP_STORED) as dst:
        for info in src.infolist():
            data = src.read(info)
            if info.filename.endswith("data.pkl"):
                assert b"numpy._core.multiarray" in data
                data = data.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
            dst.writestr(info.filename, data)
    model = export.load_checkpoint(export.build_model("sofi"), old)
    np.testing.assert_array_equal(model.transformer.level_embed.detach().numpy(),
                                  state_dict("sofi", 4)["transformer.level_embed"])


class _ObjectDtype:
    def __reduce__(self):
        return (np.dtype, ("O8", False, True))


class _ForgedDtype:
    """Pickles as a float64 dtype whose state says it holds an object field and flags say it holds none."""

    def __reduce__(self):
        return (np.dtype, ("f8", False, True), (3, "|", None, ("a",), {"a": (_ObjectDtype(), 0)}, 8, 1, 0))


class _ForgedArray:
    def __reduce__(self):
        return (np._core.multiarray._reconstruct, (np.ndarray, (0,), _ForgedDtype()),
                (1, (2,), _ForgedDtype(), False, b"\x41" * 16))


def test_a_numpy_value_of_a_forged_dtype_is_refused_without_trust(tmp_path):
    # The allowed dtype classes take any state: reading such an array's field dereferenced the bytes the
    # file wrote (0x4141..., a segfault). It loaded silently, waiting for code that would touch it.
    path = tmp_path / "forged.pth"
    torch.save({"model": {"w": torch.zeros(1)}, "args": _ForgedArray()}, path)
    with pytest.raises(CheckpointError, match="holds a numpy value of a crafted dtype"):
        read_state_dict(path)
    torch.save({"model": {"w": torch.zeros(1)}, "args": argparse.Namespace(lr=np.float64(2e-4), k=np.arange(3))},
               tmp_path / "plain.pth")
    assert list(read_state_dict(tmp_path / "plain.pth")) == ["w"]         # real numpy values load as before


def test_config_object_needs_trust_flag(tmp_path, ctrlc_weights):
    path = tmp_path / "ctrlc.pth"
    torch.save({"model": ctrlc_weights, "cfg": FakeCfgNode(MODEL="GPTran")}, path)
    with pytest.raises(CheckpointError, match="trust_pickle=True") as err:
        export.load_checkpoint(export.build_model("ctrlc"), path)
    assert "sofi-edge convert" in str(err.value)
    model = export.load_checkpoint(export.build_model("ctrlc"), path, trust_pickle=True)
    _assert_loaded(model, ctrlc_weights)


def test_bare_state_dict_with_module_prefix_and_fp16(tmp_path, ctrlc_weights):
    half = {f"module.{k}": v.half() for k, v in ctrlc_weights.items()}
    torch.save(half, tmp_path / "bare.pth")
    model = export.load_checkpoint(export.build_model("ctrlc"), tmp_path / "bare.pth")
    got = model.state_dict()["input_proj.weight"]
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, ctrlc_weights["input_proj.weight"].half().float(), rtol=0, atol=0)


def test_one_parameter_with_and_without_the_module_prefix_is_refused(tmp_path, ctrlc_weights):
    # Two values for one parameter: whichever came last would silently win.
    sd = dict(ctrlc_weights, **{"module.hl_embed.bias": torch.zeros_like(ctrlc_weights["hl_embed.bias"])})
    torch.save({"model": sd}, tmp_path / "both.pth")
    with pytest.raises(CheckpointError, match=r"holds both hl_embed.bias and module.hl_embed.bias"):
        read_state_dict(tmp_path / "both.pth")


def test_batch_norm_counters_are_dropped_where_the_official_loader_drops_them(tmp_path, ctrlc_weights):
    # The frozen batch norms drop nn.BatchNorm2d's counter, as the official FrozenBatchNorm2d does; the
    # same key on another module is still unexpected.
    counter = torch.tensor(7)
    sd = dict(ctrlc_weights, **{"backbone.0.body.bn1.num_batches_tracked": counter,
                                "backbone.0.body.layer1.0.bn2.num_batches_tracked": counter})
    torch.save({"model": sd}, tmp_path / "bn.pth")
    _assert_loaded(export.load_checkpoint(export.build_model("ctrlc"), tmp_path / "bn.pth"), ctrlc_weights)
    torch.save({"model": dict(sd, **{"input_proj.num_batches_tracked": counter})}, tmp_path / "other.pth")
    with pytest.raises(CheckpointError, match=r"unexpected 1 keys: input_proj.num_batches_tracked"):
        export.load_checkpoint(export.build_model("ctrlc"), tmp_path / "other.pth")
    # MSCC holds its backbone under two prefixes (one module): the counter is dropped under both.
    mscc = {k: torch.from_numpy(v) for k, v in state_dict("mscc", 1).items()}
    for prefix in ("ctrlc.backbone", "backbone"):
        mscc[f"{prefix}.0.body.bn1.num_batches_tracked"] = counter
    torch.save({"model": mscc}, tmp_path / "mscc.pth")
    model = export.load_checkpoint(export.build_model("mscc"), tmp_path / "mscc.pth")
    key = next(k for k in ("backbone.0.body.conv1.weight", "ctrlc.backbone.0.body.conv1.weight") if k in mscc)
    torch.testing.assert_close(model.state_dict()["backbone.0.body.conv1.weight"], mscc[key], rtol=0, atol=0)


def test_thop_leftovers_are_ignored(tmp_path, ctrlc_weights):
    sd = dict(ctrlc_weights, total_ops=torch.zeros(1), **{"input_proj.total_params": torch.zeros(1)})
    torch.save({"model": sd}, tmp_path / "thop.pth")
    _assert_loaded(export.load_checkpoint(export.build_model("ctrlc"), tmp_path / "thop.pth"), ctrlc_weights)


def test_checkpoint_of_another_arch_is_named(tmp_path, ctrlc_weights):
    torch.save({"model": ctrlc_weights}, tmp_path / "ctrlc.pth")
    with pytest.raises(CheckpointError, match="this checkpoint is CTRL-C, not SOFI") as err:
        export.load_checkpoint(export.build_model("sofi"), tmp_path / "ctrlc.pth")
    assert "--arch ctrlc" in str(err.value)
    assert "missing" in str(err.value) and "unexpected" in str(err.value)
    sofi = save_official_checkpoint("sofi", 1, tmp_path / "sofi.pth")
    with pytest.raises(CheckpointError, match="this checkpoint is SOFI, not MSCC"):
        export.load_checkpoint(export.build_model("mscc"), sofi)


def test_missing_unexpected_and_wrong_shapes_are_listed(tmp_path, ctrlc_weights):
    sd = dict(ctrlc_weights)
    del sd["hl_embed.bias"]
    sd["extra.weight"] = torch.zeros(2)
    sd["fovy_embed.weight"] = torch.zeros(2, 256)
    torch.save({"model": sd}, tmp_path / "bad.pth")
    with pytest.raises(CheckpointError) as err:
        export.load_checkpoint(export.build_model("ctrlc"), tmp_path / "bad.pth")
    text = str(err.value)
    assert "missing 1 keys: hl_embed.bias" in text
    assert "unexpected 1 keys: extra.weight" in text
    assert "fovy_embed.weight (2, 256) ≠ (1, 256)" in text
    # A key holding a newline made the error two lines, the second one forged by the file.
    sd["evil\nsofi-edge export: wrote fake.onnx"] = torch.zeros(1)
    torch.save({"model": sd}, tmp_path / "bad.pth")
    with pytest.raises(CheckpointError) as err:
        export.load_checkpoint(export.build_model("ctrlc"), tmp_path / "bad.pth")
    assert "\n" not in str(err.value) and "evil\\x0asofi-edge export: wrote fake.onnx" in str(err.value)


def test_foreign_checkpoint_is_recognised_as_none_of_ours(tmp_path):
    torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7), "fc.weight": torch.zeros(1000, 2048)},
               tmp_path / "resnet.pth")
    with pytest.raises(CheckpointError, match="not SOFI, CTRL-C or MSCC"):
        export.load_checkpoint(export.build_model("ctrlc"), tmp_path / "resnet.pth")


def test_unreadable_and_missing_files(tmp_path):
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"this is not a checkpoint at all")
    with pytest.raises(CheckpointError, match="cannot read .*garbage.pth as a PyTorch checkpoint"):
        read_state_dict(garbage)
    truncated = tmp_path / "truncated.pth"
    save_official_checkpoint("ctrlc", 1, tmp_path / "full.pth")
    truncated.write_bytes((tmp_path / "full.pth").read_bytes()[:4096])
    with pytest.raises(CheckpointError, match="cannot read"):
        read_state_dict(truncated)
    with pytest.raises(CheckpointError, match="checkpoint not found"):
        read_state_dict(tmp_path / "nope.pth")
    # A folder or a FIFO was "not found" (the path is there); a file that cannot be read is named, not an
    # OSError traceback (/proc/self/mem: EIO).
    import os
    os.mkfifo(tmp_path / "fifo.pth")
    for odd in (tmp_path, tmp_path / "fifo.pth"):
        with pytest.raises(CheckpointError, match=r"is not a regular file \(a folder, FIFO or device\)"):
            read_state_dict(odd)
    with pytest.raises(CheckpointError, match=r"cannot read /proc/self/mem \("):
        read_state_dict("/proc/self/mem")
    torch.save([1, 2, 3], tmp_path / "list.pth")
    with pytest.raises(CheckpointError, match="holds no state dict"):
        read_state_dict(tmp_path / "list.pth")


def test_convert_to_npz_roundtrip_needs_no_pickle(tmp_path, ctrlc_weights):
    src = tmp_path / "ctrlc.pth"
    torch.save({"model": ctrlc_weights, "cfg": FakeCfgNode(A=1)}, src)
    dst = export.convert_checkpoint(src, tmp_path / "ctrlc.npz", trust_pickle=True)
    with np.load(dst, allow_pickle=False) as data:
        assert str(data["__sofi_edge_arch__"]) == "ctrlc"
        np.testing.assert_array_equal(data["query_embed.weight"], ctrlc_weights["query_embed.weight"].numpy())
    _assert_loaded(export.load_checkpoint(export.build_model("ctrlc"), dst), ctrlc_weights)
    # Written beside the name and renamed: a symlink there is replaced, not written through; the input
    # itself is refused as the output; nothing temporary is left.
    (tmp_path / "target.txt").write_text("hello")
    (tmp_path / "link.npz").symlink_to(tmp_path / "target.txt")
    export.convert_checkpoint(src, tmp_path / "link.npz", trust_pickle=True)
    assert (tmp_path / "target.txt").read_text() == "hello" and not (tmp_path / "link.npz").is_symlink()
    with pytest.raises(CheckpointError, match="it is the input .*ctrlc.npz, which it would destroy"):
        export.convert_checkpoint(dst, dst)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ctrlc.npz", "ctrlc.pth", "link.npz", "target.txt"]
    # Each key is a member's name only: np.savez took them as keywords ('file' clashed with its first
    # argument, 'allow_pickle' vanished into its own).
    # A lone surrogate (UnicodeEncodeError) and a 70 000-character name (struct.error: zip names are 16-bit)
    # were tracebacks.
    for key in ("w.npy\0x", "a.npy", "../evil", "/abs", ".hidden", "__sofi_edge_arch__", "bad\udc80key", "k" * 70_000):
        torch.save({"w": torch.ones(2), key: torch.zeros(1)}, tmp_path / "bad.pth")
        with pytest.raises(CheckpointError, match=r"cannot be a .npz member name|the name convert gives the arch"):
            export.convert_checkpoint(tmp_path / "bad.pth", tmp_path / "bad.npz")
        assert not (tmp_path / "bad.npz").exists()
    (tmp_path / "bad.pth").unlink()
    odd = {"file": torch.arange(3.0), "allow_pickle": torch.ones(2), "w": torch.full((2, 2), 0.5)}
    torch.save(odd, tmp_path / "odd.pth")
    back = read_state_dict(export.convert_checkpoint(tmp_path / "odd.pth", tmp_path / "odd.npz"))
    assert sorted(back) == ["allow_pickle", "file", "w"]
    for key, value in odd.items():
        torch.testing.assert_close(back[key], value, rtol=0, atol=0)


def test_mscc_loads_with_either_backbone_prefix_only(tmp_path):
    full = {k: torch.from_numpy(v) for k, v in state_dict("mscc", 2).items()}
    only_inner = {k: v for k, v in full.items() if not k.startswith("backbone.")}
    torch.save({"model": only_inner}, tmp_path / "inner.pth")
    model = export.load_checkpoint(export.build_model("mscc"), tmp_path / "inner.pth")
    torch.testing.assert_close(model.backbone[0].body.conv1.weight, full["backbone.0.body.conv1.weight"])
    # the two prefixes are one tensor: different values are not an official file
    clash = dict(full)
    clash["backbone.0.body.conv1.weight"] = clash["backbone.0.body.conv1.weight"] + 1
    torch.save({"model": clash}, tmp_path / "clash.pth")
    with pytest.raises(CheckpointError, match="one shared parameter"):
        export.load_checkpoint(export.build_model("mscc"), tmp_path / "clash.pth")


def test_file_saved_from_our_model_loads_into_a_fresh_one(tmp_path):
    model = export.build_model("sofi")
    torch.save({"model": model.state_dict()}, tmp_path / "ours.pth")
    again = export.load_checkpoint(export.build_model("sofi"), tmp_path / "ours.pth")
    torch.testing.assert_close(again.query_embed.weight, model.query_embed.weight)


def test_guess_arch_from_official_keys():
    assert guess_arch(state_dict("sofi", 1)) == "sofi"
    assert guess_arch(state_dict("ctrlc", 1)) == "ctrlc"
    assert guess_arch(state_dict("mscc", 1)) == "mscc"
    # Every Deformable-DETR has transformer.level_embed; without SOFI's line branch it is none of ours.
    detr = ["transformer.level_embed", "class_embed.0.weight", "bbox_embed.0.layers.0.weight", "query_embed.weight"]
    assert guess_arch(detr) is None


class RunsCodeOnLoad:
    """A pickle payload: unpickling it calls ``_write_marker(path)``, i.e. runs code from the file."""

    def __init__(self, marker) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (_write_marker, (self.marker,))


def _write_marker(path: str) -> str:
    with open(path, "w") as f:
        f.write("the checkpoint ran code")
    return path


def test_checkpoint_whose_pickle_runs_code_is_refused_without_trust(tmp_path, ctrlc_weights):
    from runtime.cli import main as cli

    marker = tmp_path / "marker.txt"
    ckpt = tmp_path / "evil.pth"
    torch.save({"model": ctrlc_weights, "cfg": RunsCodeOnLoad(marker)}, ckpt)
    with pytest.raises(CheckpointError, match="unpickling it can run code from the file"):
        export.load_checkpoint(export.build_model("ctrlc"), ckpt)
    with pytest.raises(CheckpointError, match="trust_pickle=True"):
        export.convert_checkpoint(ckpt, tmp_path / "out.npz")
    with pytest.raises(CheckpointError, match="--trust-checkpoint"):
        export.export_onnx("ctrlc", tmp_path / "out.onnx", checkpoint=ckpt, verify=False)
    assert cli.main(["convert", str(ckpt), str(tmp_path / "cli.npz")]) == 2
    assert cli.main(["export", "--arch", "ctrlc", "--checkpoint", str(ckpt), "--out", str(tmp_path / "cli.onnx"),
                     "--no-verify"]) == 2
    assert not marker.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["evil.pth"]       # nothing written either
    # The payload is real: trusting the file runs it (which is why trust is opt-in).
    export.load_checkpoint(export.build_model("ctrlc"), ckpt, trust_pickle=True)
    assert marker.read_text() == "the checkpoint ran code"


def test_crafted_tensor_files_are_refused_before_their_data_is_copied(tmp_path, ctrlc_weights):
    # A 1.6 KB .pth of one expanded number (2^28 elements) became a 1 GB .npz; a 522 KB .npz of zeros
    # inflated to 512 MiB; both are refused from what they declare, before any copy.
    # A meta tensor (shape only: torch.load's map_location leaves it so) holds no numbers to load.
    torch.save({"model": {"w": torch.empty(4, device="meta")}}, tmp_path / "meta.pth")
    with pytest.raises(CheckpointError, match=r"meta.pth: w is a meta tensor, which holds no values"):
        read_state_dict(tmp_path / "meta.pth")
    torch.save({"model": {"w": torch.zeros(1).expand(2**28)}}, tmp_path / "expanded.pth")
    with pytest.raises(CheckpointError, match=r"expanded.pth: w \(268435456,\) repeats 4 bytes of storage"):
        read_state_dict(tmp_path / "expanded.pth")
    torch.save({"model": {"a": torch.zeros(2**27), "b": torch.zeros(2**27 + 1)}}, tmp_path / "many.pth")
    with pytest.raises(CheckpointError, match=r"many.pth holds more than 268435456 numbers \(at b\)"):
        read_state_dict(tmp_path / "many.pth")
    (tmp_path / "many.pth").unlink()
    np.savez_compressed(tmp_path / "bomb.npz", w=np.zeros(2**28 + 1, np.uint8))
    with pytest.raises(CheckpointError, match=r"bomb.npz declares more than 268435456 numbers \(at w, "):
        read_state_dict(tmp_path / "bomb.npz")
    np.savez(tmp_path / "complex.npz", w=np.zeros(3, np.complex64))
    with pytest.raises(CheckpointError, match="complex.npz: w is complex64, not real numbers"):
        read_state_dict(tmp_path / "complex.npz")
    torch.save({"model": {"w": torch.zeros(3, dtype=torch.complex64)}}, tmp_path / "complex.pth")
    with pytest.raises(CheckpointError, match=r"complex.pth: w is a torch.strided torch.complex64 tensor"):
        read_state_dict(tmp_path / "complex.pth")
    # Views that do not repeat storage are parameters like any other (a transposed one, one of a flat buffer).
    flat = torch.arange(12, dtype=torch.float32)
    torch.save({"model": {"t": flat.view(3, 4).t(), "tail": flat[6:]}}, tmp_path / "views.pth")
    sd = read_state_dict(tmp_path / "views.pth")
    assert sd["t"].shape == (4, 3) and sd["tail"].tolist() == list(range(6, 12))


def test_weights_of_the_wrong_type_or_not_finite_are_named(tmp_path, ctrlc_weights):
    sd = dict(ctrlc_weights)
    sd["hl_embed.bias"] = torch.full_like(sd["hl_embed.bias"], float("nan"))
    sd["fovy_embed.bias"] = torch.full_like(sd["fovy_embed.bias"], float("inf"))
    torch.save({"model": sd}, tmp_path / "nan.pth")
    with pytest.raises(CheckpointError, match=r"nan.pth: 2 tensor\(s\) hold NaN or infinity") as err:
        read_state_dict(tmp_path / "nan.pth")
    assert "fovy_embed.bias" in str(err.value) and "hl_embed.bias" in str(err.value)
    sd = dict(ctrlc_weights, **{"hl_embed.weight": ctrlc_weights["hl_embed.weight"].to(torch.int8)})
    torch.save({"model": sd}, tmp_path / "int8.pth")
    with pytest.raises(CheckpointError, match=r"wrong shape or type for 1 keys: hl_embed.weight torch.int8 for "
                                              r"torch.float32") as err:
        export.load_checkpoint(export.build_model("ctrlc"), tmp_path / "int8.pth")
    assert "\n" not in str(err.value)


def test_crafted_zip_records_are_refused_from_the_directory(tmp_path):
    # A raw (non-.npy) member that numpy reads past its header check; a .pth whose record is deflated
    # (torch.save stores them): 256 KB inflated to 256 MB before the element cap could apply.
    import zipfile

    np.savez(tmp_path / "raw.npz", w=np.zeros(3, np.float32))
    with zipfile.ZipFile(tmp_path / "raw.npz", "a", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("w", bytes(1 << 20))
    with pytest.raises(CheckpointError, match="raw.npz holds 'w', which is no .npy member"):
        read_state_dict(tmp_path / "raw.npz")
    torch.save({"model": {"w": torch.zeros(1 << 20)}}, tmp_path / "stored.pth")
    assert read_state_dict(tmp_path / "stored.pth")["w"].shape == (1 << 20,)
    with zipfile.ZipFile(tmp_path / "stored.pth") as src, \
            zipfile.ZipFile(tmp_path / "deflated.pth", "w", compression=zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            dst.writestr(info.filename, src.read(info))
    with pytest.raises(CheckpointError, match=r"deflated.pth: its record .*data/0 inflates from \d+ to 4194304 bytes"):
        read_state_dict(tmp_path / "deflated.pth")


def test_a_pth_zip_is_read_as_torch_reads_it(tmp_path):
    # torch tells a zip by its first bytes and takes the central directory where the end record says;
    # zipfile scans the end and looks just before the record. A comment ending in the end signature hid the
    # zip from zipfile.is_zipfile, and a second directory planted before the end showed zipfile other sizes.
    import struct
    import zipfile

    torch.save({"model": {"w": torch.zeros(1 << 20)}}, tmp_path / "stored.pth")
    with zipfile.ZipFile(tmp_path / "stored.pth") as src, \
            zipfile.ZipFile(tmp_path / "deflated.pth", "w", compression=zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            dst.writestr(info.filename, src.read(info))
    data = (tmp_path / "deflated.pth").read_bytes()
    end = data.rfind(b"PK\x05\x06")
    (tmp_path / "comment.pth").write_bytes(data[:end + 20] + b"\x04\x00" + b"PK\x05\x06")
    with pytest.raises(CheckpointError, match="comment.pth"):
        read_state_dict(tmp_path / "comment.pth")
    size, offset = struct.unpack("<II", data[end + 12:end + 20])
    honest = bytearray(data[offset:offset + size])
    at = 0
    while at < len(honest):                              # a copy whose records inflate to what they hold
        honest[at + 24:at + 28] = honest[at + 20:at + 24]
        at += 46 + sum(struct.unpack("<HHH", honest[at + 28:at + 34]))
    (tmp_path / "two_directories.pth").write_bytes(data[:offset + size] + bytes(honest) + data[end:])
    with pytest.raises(CheckpointError, match="its central directory is not where its end record says"):
        read_state_dict(tmp_path / "two_directories.pth")
    # A legacy (non-zip) checkpoint whose data hold the end signature is read as torch reads it.
    w = torch.zeros(16)
    w[8] = struct.unpack("<f", b"PK\x05\x06")[0]
    torch.save({"model": {"w": w}}, tmp_path / "legacy.pth", _use_new_zipfile_serialization=False)
    assert torch.equal(read_state_dict(tmp_path / "legacy.pth")["w"], w)
