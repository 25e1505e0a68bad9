"""ONNX export of the three models in both deformable-attention modes (issue: export)."""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest

torch = pytest.importorskip("torch", reason="needs PyTorch: install the export extra, pip install -e '.[export,test]'")

from custom_ops import msda as custom_ops  # noqa: E402
from export import export_onnx  # noqa: E402
from export.checkpoint import CheckpointError  # noqa: E402
from export.onnx_export import ExportError  # noqa: E402
from export.output_file import temporary_path  # noqa: E402
from tests.support import REPO  # noqa: E402
from tests.support.official_fixtures import (ARCHS, CASES, expected_outputs, load_case, model_inputs,  # noqa: E402
                                             save_official_checkpoint, state_dict)
from runtime.cli import main as cli  # noqa: E402
from runtime.constants import MSDA_DOMAIN  # noqa: E402
from runtime.pipeline.metadata import ModelSpec  # noqa: E402

TOL = 1e-4
MODES = ("grid_sample", "custom")


def session(path, threads: int = 2) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    custom_ops.register(so)
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


@pytest.mark.parametrize("case_name", CASES)
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("arch", ARCHS)
def test_onnxruntime_matches_official(arch, mode, case_name, exported):
    result = exported(arch, mode, case_name)
    case = load_case(arch, case_name)
    sess = session(result.path)
    names = [o.name for o in sess.get_outputs()]
    got = dict(zip(names, sess.run(None, model_inputs(arch, case))))
    want = expected_outputs(case)
    assert sorted(got) == sorted(want)
    for name, value in want.items():
        diff = float(np.abs(got[name] - value).max())
        assert diff <= TOL, f"{arch}/{mode}/{case_name} {name}: {diff:.3g}"


def test_graph_structure_and_metadata(exported):
    result = exported("sofi", "custom", "street")
    model = onnx.load(str(result.path))
    onnx.checker.check_model(model)
    custom = [n for n in model.graph.node if n.domain == MSDA_DOMAIN]
    assert len(custom) == 12 and all(n.op_type == "MSDeformAttn" and len(n.input) == 5 for n in custom)
    assert [i.name for i in model.graph.input] == ["image", "lines", "line_mask", "segs"]
    assert model.graph.input[0].type.tensor_type.shape.dim[0].dim_param     # dynamic batch
    assert not model.graph.node[0].domain and not any(i.data_location for i in model.graph.initializer)
    spec = ModelSpec.from_props({p.key: p.value for p in model.metadata_props})
    assert spec.arch == "sofi" and spec.msda == "custom" and spec.op_domain == MSDA_DOMAIN
    assert spec.input_size == 512 and spec.num_lines == 512 and spec.samples_per_segment == 16
    assert spec.mean == (0.485, 0.456, 0.406) and spec.std == (0.229, 0.224, 0.225)
    assert spec.random_weights is False and len(spec.checkpoint_sha256) == 64
    assert spec.aux_layers == 5 and spec.outputs[5] == "pred_zvp_aux0"
    assert spec.output_semantics["fovy"] == "radians"
    decomposed = onnx.load(str(exported("sofi", "grid_sample", "street").path), load_external_data=False)
    assert not any(n.domain == MSDA_DOMAIN for n in decomposed.graph.node)
    assert sum(n.op_type == "GridSample" for n in decomposed.graph.node) == 2 + 2 * 12


def test_ctrlc_has_no_deformable_attention_in_either_mode(exported):
    for arch in ("ctrlc", "mscc"):
        model = onnx.load(str(exported(arch, "custom", "street").path), load_external_data=False)
        spec = ModelSpec.from_props({p.key: p.value for p in model.metadata_props})
        assert spec.msda == "none" and not spec.needs_custom_op
        assert {i.name for i in model.graph.input} == {"image", "lines", "line_mask"}


def test_batch_is_dynamic_and_nothing_is_frozen(exported):
    """Two different inputs in one batch give what each gives alone (and the fixture's output)."""
    street, mosaic = load_case("ctrlc", "street"), load_case("ctrlc", "mosaic")
    sess = session(exported("ctrlc", "grid_sample", "street").path)
    a, b = model_inputs("ctrlc", street), model_inputs("ctrlc", mosaic)
    single_a, single_b = sess.run(["pred_zvp"], a)[0], sess.run(["pred_zvp"], b)[0]
    both = sess.run(["pred_zvp"], {k: np.concatenate([a[k], b[k]]) for k in a})[0]
    np.testing.assert_allclose(single_a, street["out.pred_zvp"], atol=TOL)
    np.testing.assert_allclose(both, np.concatenate([single_a, single_b]), atol=1e-5)
    assert np.abs(single_a - single_b).max() > 1e-3


def test_one_thread_and_two_threads_agree_in_custom_mode(exported):
    path = exported("sofi", "custom", "mosaic").path
    feeds = model_inputs("sofi", load_case("sofi", "mosaic"))
    one, two = session(path, 1).run(None, feeds), session(path, 2).run(None, feeds)
    assert max(float(np.abs(x - y).max()) for x, y in zip(one, two)) <= 1e-5


def test_verify_compares_with_torch_on_a_fresh_input(tmp_path):
    # A fixed batch of 2: verified on two images (on one, onnxruntime refused the feed's shape).
    result = export_onnx("ctrlc", tmp_path / "r.onnx", random_init=True, batch=2)
    assert result.max_abs_diff is not None and result.max_abs_diff <= TOL
    model = onnx.load(str(result.path), load_external_data=False)
    assert model.graph.input[0].type.tensor_type.shape.dim[0].dim_value == 2
    spec = ModelSpec.from_props({p.key: p.value for p in model.metadata_props})
    assert spec.random_weights is True and spec.checkpoint_sha256 == "" and spec.aux_layers == 0
    assert [o.name for o in model.graph.output] == list(spec.outputs) == [
        "pred_zvp", "pred_fovy", "pred_hl", "pred_vline_logits", "pred_hline_logits"]


# --- error paths -----------------------------------------------------------------------------

def test_checkpoint_of_another_arch(tmp_path):
    ckpt = save_official_checkpoint("ctrlc", 1, tmp_path / "ctrlc.pth")
    with pytest.raises(CheckpointError, match="this checkpoint is CTRL-C, not SOFI"):
        export_onnx("sofi", tmp_path / "x.onnx", checkpoint=ckpt)
    assert not (tmp_path / "x.onnx").exists()


def test_unreadable_checkpoint(tmp_path):
    bad = tmp_path / "bad.pth"
    bad.write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot read"):
        export_onnx("ctrlc", tmp_path / "x.onnx", checkpoint=bad)


def test_unwritable_output(tmp_path):
    with pytest.raises(ExportError, match="does not exist"):
        export_onnx("ctrlc", tmp_path / "missing" / "x.onnx", random_init=True)
    (tmp_path / "dir.onnx").mkdir()
    with pytest.raises(ExportError, match="cannot write"):
        export_onnx("ctrlc", tmp_path / "dir.onnx", random_init=True, verify=False)


def test_outputs_that_cannot_be_written_are_refused_before_any_work(tmp_path, monkeypatch):
    ckpt = tmp_path / "ctrlc.pth"
    ckpt.write_bytes(b"the user's checkpoint")
    for out, cause in ((ckpt, f"it is the input {ckpt}, which it would destroy"),
                       (tmp_path / ".", "it is a folder"), (Path("/"), "give a file name, not a folder")):
        with pytest.raises(ExportError, match=re.escape(cause)):
            export_onnx("ctrlc", out, checkpoint=ckpt)
    assert ckpt.read_bytes() == b"the user's checkpoint"
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ExportError, match="give a file name, not a folder"):
        export_onnx("ctrlc", Path("."), random_init=True)
    for batch in (0, -1, 1025, True):
        with pytest.raises(ExportError, match=r"--batch must be 1 to 1024 \(or left out for a dynamic batch\)"):
            export_onnx("ctrlc", tmp_path / "x.onnx", random_init=True, batch=batch)
    # The temporary name beside the output is hidden, says whose it is and stays short, whatever the
    # output's (255 bytes is a legal name); one the system refuses is named, not a traceback.
    long = temporary_path(tmp_path / ("a" * 250 + ".onnx")).name
    assert len(long) == 96 and long.startswith("." + "a" * 64 + ".sofi-edge-") and long.endswith(".tmp")
    assert re.fullmatch(r"\.x\.onnx\.sofi-edge-[0-9a-f]{16}\.tmp", temporary_path(tmp_path / "x.onnx").name)
    # 64 bytes of the name, not characters: 60 four-byte characters are a legal 245-byte name.
    wide = temporary_path(tmp_path / ("\U0001F600" * 60 + ".onnx")).name
    assert len(os.fsencode(wide)) == 96 and wide.startswith("." + "\U0001F600" * 16 + ".sofi-edge-")
    with pytest.raises(ExportError, match="cannot write .*a.onnx: File name too long"):
        export_onnx("ctrlc", tmp_path / ("a" * 300 + ".onnx"), random_init=True)


@pytest.mark.parametrize("opset", [12, 17, 99])
def test_unknown_opset(tmp_path, opset):
    with pytest.raises(ExportError, match=f"opset {opset} is not supported: choose 18–23"):
        export_onnx("ctrlc", tmp_path / "x.onnx", random_init=True, opset=opset)


def test_weights_must_be_chosen_explicitly(tmp_path):
    with pytest.raises(ExportError, match="--random-init"):
        export_onnx("ctrlc", tmp_path / "x.onnx")


def test_cli_reports_errors_with_nonzero_exit(tmp_path, capsys):
    ckpt = save_official_checkpoint("mscc", 1, tmp_path / "mscc.pth")
    code = cli.main(["export", "--arch", "ctrlc", "--checkpoint", str(ckpt), "--out", str(tmp_path / "x.onnx")])
    assert code == 2
    assert "this checkpoint is MSCC, not CTRL-C" in capsys.readouterr().err
    code = cli.main(["export", "--arch", "ctrlc", "--random-init", "--opset", "5", "--out", str(tmp_path / "y.onnx")])
    assert code == 2 and "opset 5 is not supported" in capsys.readouterr().err



def test_flags_the_export_would_not_read_are_refused(tmp_path, capsys):
    """--msda custom for CTRL-C (no deformable attention: the file said msda=none) and --trust-checkpoint
    with nothing to unpickle were accepted and ignored; each is one line and exit 2, nothing written."""
    np.savez(tmp_path / "w.npz", w=np.zeros(2))
    out = str(tmp_path / "x.onnx")
    for args, cause in ((["export", "--arch", "ctrlc", "--random-init", "--msda", "custom", "--out", out],
                         "CTRL-C has none (leave --msda out)"),
                        (["export", "--arch", "mscc", "--random-init", "--trust-checkpoint", "--out", out],
                         "--random-init reads none"),
                        (["export", "--arch", "sofi", "--checkpoint", str(tmp_path / "w.npz"), "--trust-checkpoint",
                          "--out", out], "a .npz holds no pickle"),
                        (["convert", "--trust-checkpoint", str(tmp_path / "w.npz"), str(tmp_path / "v.npz")],
                         "a .npz holds no pickle")):
        assert cli.main(args) == 2, args
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and cause in err, (args, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w.npz"]
    # A file already at the output is replaced, as before, and the line now says so.
    for replaced in (False, True):
        assert cli.main(["convert", str(tmp_path / "w.npz"), str(tmp_path / "v.npz")]) == 0
        said = capsys.readouterr().out.strip()
        assert said == f"wrote {tmp_path / 'v.npz'}" + ("; it replaced the file that was there" if replaced else "")


def test_export_without_onnx_says_which_extra(tmp_path):
    # torch installed but not onnx (or onnxscript): the install hint, not a traceback from the lazy import.
    blocked = tmp_path / "blocked"
    for name in ("onnx", "onnxscript"):
        (blocked / name).mkdir(parents=True)
        (blocked / name / "__init__.py").write_text(f"raise ModuleNotFoundError('blocked', name={name!r})\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(blocked), str(REPO)])}
    res = subprocess.run([sys.executable, "-m", "runtime.cli", "export", "--arch", "ctrlc", "--random-init",
                          "--out", str(tmp_path / "x.onnx")], capture_output=True, text=True, env=env, cwd=REPO,
                         timeout=300)
    assert res.returncode == 2, res.stderr
    assert "sofi-edge export needs PyTorch and onnx: install the export extra" in res.stderr
    assert "Traceback" not in res.stderr and not (tmp_path / "x.onnx").exists()


def test_failed_verification_leaves_no_file_and_keeps_the_old_one(tmp_path):
    # A checkpoint whose zenith head has weights near float32's limit: finite (a NaN weight is refused at
    # load since round 14), but the head's sums overflow to inf and NaN in onnxruntime and torch alike,
    # which no tolerance accepts, so verification really fails. The file at --out is untouched.
    out = tmp_path / "model.onnx"
    out.write_bytes(b"earlier export")
    sd = {k: torch.from_numpy(v) for k, v in state_dict("ctrlc", 2).items()}
    key = next(k for k in sd if k.endswith(".weight") and "zvp" in k)
    sd[key] = sd[key].clone()
    sd[key].view(-1)[:] = torch.where(torch.arange(sd[key].numel()) % 2 == 0, 3e38, -3e38)
    ckpt = tmp_path / "nan.pth"
    torch.save({"model": sd}, ckpt)
    with pytest.raises(ExportError, match=rf"verification failed: .* the export of {out} is not trustworthy, "
                                          r"so it was not written"):
        export_onnx("ctrlc", out, checkpoint=ckpt)
    assert out.read_bytes() == b"earlier export"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx", "nan.pth"]      # no temporary left
    # Verified: renamed into place, with the permissions a plainly written file gets.
    good = export_onnx("ctrlc", out, checkpoint=save_official_checkpoint("ctrlc", 2, tmp_path / "ok.pth"))
    assert good.path == out and onnx.load(str(out)).graph.output[0].name == "pred_zvp"
    umask = os.umask(0)
    os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o666 & ~umask
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx", "nan.pth", "ok.pth"]
