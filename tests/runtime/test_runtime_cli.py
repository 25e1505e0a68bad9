"""``sofi-edge calibrate`` end to end, in subprocesses where importing torch fails."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.support.runtime_models import perfect_outputs, toy_model
from tests.support.photos import photo, write_clip
from tests.support import REPO

CAMERA = {k: v[0] for k, v in perfect_outputs("ctrlc", 5.0, -3.0, 480.0, 640, 640).items()
          if k in ("pred_zvp", "pred_fovy", "pred_hl")}


@pytest.fixture(scope="module")
def no_torch(tmp_path_factory) -> Path:
    """A folder whose ``torch`` package raises ImportError and records that someone tried."""
    root = tmp_path_factory.mktemp("no_torch")
    (root / "torch").mkdir()
    marker = root / "torch_was_imported"
    (root / "torch" / "__init__.py").write_text(
        f"open({str(marker)!r}, 'a').write('x')\nraise ImportError('torch is blocked in this test')\n")
    return root


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("inputs")
    folder = root / "photos" / "nested"
    folder.mkdir(parents=True)
    cv2.imwrite(str(root / "photos" / "rocket.jpg"), photo("rocket"))
    cv2.imwrite(str(folder / "camera.png"), photo("camera"))
    (root / "photos" / "readme.txt").write_text("not an image, ignored in folders")
    (root / "broken.jpg").write_text("not an image")
    cv2.imwrite(str(root / "flat.png"), np.full((240, 320, 3), 90, np.uint8))
    video = write_clip(root / "clip.avi", photo("coffee"), 7, shift=3)
    return {"root": root, "rocket": root / "photos" / "rocket.jpg", "photos": root / "photos",
            "broken": root / "broken.jpg", "flat": root / "flat.png", "video": video,
            "model": toy_model(root / "toy.onnx", "ctrlc", camera=CAMERA),
            "plain": toy_model(root / "plain.onnx", "ctrlc", metadata=False)}


def sofi_edge(args: list, no_torch: Path) -> subprocess.CompletedProcess:
    """``python -m runtime.cli.main`` (what the ``sofi-edge`` console script runs) with torch blocked."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(no_torch), str(REPO)])}
    return subprocess.run([sys.executable, "-m", "runtime.cli", *map(str, args)], capture_output=True,
                          text=True, env=env, cwd=REPO, timeout=120)


def test_torch_is_really_blocked(no_torch):
    env = {**os.environ, "PYTHONPATH": str(no_torch)}
    res = subprocess.run([sys.executable, "-c", "import torch"], capture_output=True, text=True, env=env)
    assert res.returncode != 0 and "torch is blocked" in res.stderr
    (no_torch / "torch_was_imported").unlink()


def test_calibrate_json_without_torch(inputs, no_torch, tmp_path):
    res = sofi_edge(["calibrate", inputs["rocket"], inputs["photos"], "--model", inputs["model"], "--json",
                     "--threads", "1", "--provider", "cpu", "--draw", tmp_path / "drawn"], no_torch)
    assert res.returncode == 0, res.stderr
    rows = [json.loads(line) for line in res.stdout.splitlines()]
    assert [Path(r["input"]).name for r in rows] == ["rocket.jpg", "camera.png", "rocket.jpg"]
    for r in rows:
        assert r["pitch"] == pytest.approx(5.0, abs=1e-4) and r["roll"] == pytest.approx(3.0, abs=1e-4)
        assert r["model"]["arch"] == "ctrlc" and r["lines"]["backend"] in ("native", "pylsd")
    assert rows[0]["image_size"] == [640, 427] and rows[1]["image_size"] == [512, 512]
    assert sorted(p.name for p in (tmp_path / "drawn").iterdir()) == ["camera.jpg", "rocket.jpg", "rocket_2.jpg"]
    assert not (no_torch / "torch_was_imported").exists(), "the runtime tried to import torch"


def test_bad_inputs_are_reported_and_skipped(inputs, no_torch):
    res = sofi_edge(["calibrate", inputs["broken"], inputs["root"] / "missing.jpg", inputs["flat"],
                     inputs["rocket"], "--model", inputs["model"]], no_torch)
    assert res.returncode == 1
    lines = res.stdout.splitlines()
    assert lines[0].split()[:3] == ["pitch", "roll", "vfov"] and len(lines) == 2 and "rocket.jpg" in lines[1]
    assert float(lines[1].split()[0]) == pytest.approx(5.0, abs=0.01)
    err = res.stderr
    assert "missing.jpg: no such file or folder; skipped" in err
    assert "broken.jpg: not a readable image" in err
    assert "flat.png" in err and "no segment longer than 10 px" in err
    assert "3 input(s) failed, 1 calibrated" in err


def test_video_every_kth_frame(inputs, no_torch):
    res = sofi_edge(["calibrate", inputs["video"], "--model", inputs["model"], "--json", "--every", "3"],
                    no_torch)
    assert res.returncode == 0, res.stderr
    rows = [json.loads(line) for line in res.stdout.splitlines()]
    assert [r["frame"] for r in rows] == [0, 3, 6] and all(r["image_size"] == [320, 240] for r in rows)


def test_model_errors_are_clear(inputs, no_torch, tmp_path):
    res = sofi_edge(["calibrate", inputs["rocket"], "--model", inputs["plain"]], no_torch)
    assert res.returncode == 2 and "no sofi-edge metadata" in res.stderr and "sofi-edge export" in res.stderr
    custom = toy_model(tmp_path / "custom.onnx", "sofi", custom_node=True)
    env_lib = {"SOFI_EDGE_CACHE": str(tmp_path / "empty_cache")}      # a cache without built libraries
    env = {**os.environ, **env_lib, "PYTHONPATH": os.pathsep.join([str(no_torch), str(REPO)])}
    res = subprocess.run([sys.executable, "-m", "runtime.cli", "calibrate", str(inputs["rocket"]),
                          "--model", str(custom)], capture_output=True, text=True, env=env, cwd=REPO, timeout=120)
    assert res.returncode == 2 and "sofi_edge:MSDeformAttn" in res.stderr
    assert "python -m custom_ops.build" in res.stderr


def test_calibrate_without_a_model_uses_vanishing_points(inputs, no_torch, tmp_path):
    """No --model: the weight-free calibrator, without torch; a structureless image is skipped, exit 1."""
    from runtime.evaluation.synth import sample

    scene = sample(3, 0, 640, 480)
    street = tmp_path / "street.png"
    cv2.imwrite(str(street), scene.image)
    res = sofi_edge(["calibrate", street, inputs["flat"], "--json"], no_torch)
    assert res.returncode == 1
    assert "flat.png" in res.stderr and "no reliable vanishing points" in res.stderr
    (result,) = [json.loads(line) for line in res.stdout.splitlines()]
    assert result["model"]["arch"] == "classical" and result["quality"]["reliable"] is True
    assert abs(result["pitch"] - scene.camera.pitch) < 1.0
    assert abs(result["roll"] + scene.camera.roll) < 1.0          # roll is minus the GSV column
    assert abs(result["vfov"] - scene.camera.vfov) < 3.0
    assert not (no_torch / "torch_was_imported").exists()


def test_a_closed_pipe_ends_quietly_with_sigpipe_status(inputs):
    """``sofi-edge calibrate … --json | head``: a reader that went away is no traceback, exit 141."""
    read_end, write_end = os.pipe()
    os.close(read_end)  # every write to the pipe now fails with EPIPE
    try:
        res = subprocess.run([sys.executable, "-m", "runtime.cli", "calibrate", str(inputs["rocket"]),
                              "--model", str(inputs["model"]), "--json", "--threads", "1", "--provider", "cpu"],
                             stdout=write_end, stderr=subprocess.PIPE, text=True, cwd=REPO, timeout=120,
                             env={**os.environ, "PYTHONPATH": str(REPO)})
    finally:
        os.close(write_end)
    assert res.returncode == 141, res.stderr
    assert "Traceback" not in res.stderr and "BrokenPipeError" not in res.stderr
