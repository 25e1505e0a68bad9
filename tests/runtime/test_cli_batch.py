"""`sofi-edge calibrate` over a batch: what a video's name means, a drawing or stdout that cannot be
written, an interrupt, options refused before any input is read, names that are not UTF-8 in JSON."""
from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from tests.support import REPO
from tests.support.photos import photo, write_clip

PROG = "sofi-edge calibrate"


def calibrate(args: list, cwd: Path = REPO, **run) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "runtime.cli", "calibrate", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, timeout=300, env={**os.environ, "PYTHONPATH": str(REPO)}, **run)


def test_a_video_is_opened_as_the_local_file_its_name_says(tmp_path):
    # FFmpeg read "2024-05-01T12:30:00.avi" as a URL of protocol "2024-05-01T12" (the clip could not be
    # opened) and "cache:real.avi" as real.avi through its cache protocol; OpenCV's image-sequence reader
    # read "j%d.avi" as j0.avi, j1.avi, ... Each name is now that file, opened by FFmpeg.
    write_clip(tmp_path / "2024-05-01T12:30:00.avi", photo("rocket"), 3, shift=4)
    write_clip(tmp_path / "real.avi", photo("rocket"), 12, shift=4)
    (tmp_path / "cache:real.avi").write_bytes(cv2.imencode(".jpg", photo("brick"))[1].tobytes())   # not a video
    write_clip(tmp_path / "j0.avi", photo("rocket"), 2)
    (tmp_path / "j%d.avi").write_bytes(b"not a video")
    res = calibrate(["2024-05-01T12:30:00.avi", "cache:real.avi", "j%d.avi", "--json"], cwd=tmp_path)
    rows = [json.loads(line) for line in res.stdout.splitlines()]
    stamped = [r["frame"] for r in rows if r["input"] == "2024-05-01T12:30:00.avi"]
    assert stamped and "2024-05-01T12:30:00.avi: OpenCV cannot open" not in res.stderr, res.stderr
    assert len([r for r in rows if r["input"] == "cache:real.avi"]) <= 1      # its own single frame, at most
    assert not [r for r in rows if r["input"] == "j%d.avi"]
    assert "j%d.avi: OpenCV cannot open this video" in res.stderr and res.returncode == 1


def _file_size_limit(limit: int):
    """A ``preexec_fn`` capping the files the child writes at ``limit`` bytes (Python ignores SIGXFSZ, so
    its writes fail with EFBIG: a full disk)."""
    return lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))


def test_a_drawing_that_cannot_be_written_loses_no_result_and_leaves_no_part(tmp_path):
    # A full disk (here a file-size limit): the row was computed, so it is printed; the drawing's failure is
    # its own line, the run exits 1, and no truncated JPEG is left to block the name on a rerun.
    assert cv2.imwrite(str(tmp_path / "rocket.jpg"), photo("rocket"))
    res = calibrate([tmp_path / "rocket.jpg", "--draw", tmp_path / "drawn"], preexec_fn=_file_size_limit(8192))
    assert res.returncode == 1, res.stderr
    assert res.stdout.splitlines()[1].endswith("rocket.jpg")
    assert "rocket.jpg: cannot write" in res.stderr and "(File too large)" in res.stderr
    assert res.stderr.strip().endswith("0 input(s) failed, 1 calibrated, 1 drawing(s) not written")
    assert list((tmp_path / "drawn").iterdir()) == []


def test_a_long_name_is_drawn_under_a_shortened_one(tmp_path):
    name = tmp_path / ("r" * 250 + ".jpg")
    assert cv2.imwrite(str(name), photo("rocket"))
    res = calibrate([name, "--draw", tmp_path / "drawn"])
    assert res.returncode == 0, res.stderr
    assert [p.name for p in (tmp_path / "drawn").iterdir()] == ["r" * 200 + ".jpg"]


def test_options_numpy_would_refuse_per_input_are_refused_at_once(tmp_path):
    for seed in ("-1", str(2**32), "x"):
        res = calibrate([photo("rocket"), "--seed", seed])
        assert res.returncode == 2 and "argument --seed:" in res.stderr and res.stdout == "", res.stderr


def test_the_seed_limit_leaves_room_for_the_ensemble_under_numpys_top():
    import argparse

    from runtime.cli.common import seed_type

    assert seed_type("0") == 0 and seed_type(str(2**32 - 32)) == 2**32 - 32      # + 31 ensemble seeds ≤ 2^32 - 1
    with pytest.raises(argparse.ArgumentTypeError, match=r"0 to 4294967264 \(2\^32 - 1 less the 31 seeds"):
        seed_type(str(2**32 - 31))


def test_stdout_that_cannot_take_the_results_stops_the_run_with_one_line(tmp_path):
    assert cv2.imwrite(str(tmp_path / "rocket.jpg"), photo("rocket"))
    with open("/dev/full", "w") as full:
        res = subprocess.run([sys.executable, "-m", "runtime.cli", "calibrate", str(tmp_path / "rocket.jpg"),
                              "--json"], stdout=full, stderr=subprocess.PIPE, text=True, cwd=REPO, timeout=300,
                             env={**os.environ, "PYTHONPATH": str(REPO)})
    assert res.returncode == 2
    assert res.stderr.strip() == (f"{PROG}: error: cannot write the results to stdout (No space left on device)")


def test_an_interrupt_says_how_far_the_run_got_without_a_traceback(tmp_path):
    assert cv2.imwrite(str(tmp_path / "rocket.jpg"), photo("rocket"))
    proc = subprocess.Popen([sys.executable, "-m", "runtime.cli", "calibrate", *[str(tmp_path / "rocket.jpg")] * 200],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    header, first = proc.stdout.readline(), proc.stdout.readline()   # one image done: interrupt the rest
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and header.split()[0] == "pitch" and first.strip().endswith("rocket.jpg")
    assert "Traceback" not in err and f"{PROG}: interrupted: " in err and " calibrated, 0 failed before it" in err


def test_json_names_that_are_not_utf8_stay_apart(tmp_path):
    # A lone surrogate in JSON decodes to U+FFFD in jq or node: two such names became one. They are now
    # written as the --ray results keys are: the bytes as \xNN, backslashes doubled, marked.
    folder = os.fsencode(tmp_path)
    for raw in (b"bad\xffname.jpg", b"bad\xfename.jpg"):
        with open(folder + b"/" + raw, "wb") as fh:
            fh.write(cv2.imencode(".jpg", photo("rocket"))[1].tobytes())
    res = calibrate([tmp_path, "--json"])
    names = sorted(Path(json.loads(line)["input"]).name for line in res.stdout.splitlines())
    assert names == ["bad\\xfename.jpg (name not UTF-8)", "bad\\xffname.jpg (name not UTF-8)"], res.stderr


def test_a_relative_video_under_a_folder_whose_name_is_not_utf8_opens(tmp_path):
    folder = os.fsencode(tmp_path) + b"/\xe9dir"
    os.mkdir(folder)
    write_clip(tmp_path / "v.avi", photo("rocket"), 2)             # OpenCV's writer would crash on the name
    os.rename(tmp_path / "v.avi", folder + b"/v.avi")
    res = calibrate(["v.avi", "--json"], cwd=Path(os.fsdecode(folder)))
    assert [json.loads(line)["frame"] for line in res.stdout.splitlines()] == [0, 1], res.stderr


def test_a_drawing_that_fails_any_way_keeps_the_run_going(tmp_path, monkeypatch, capsys):
    from runtime.cli import calibrate as calibrate_cli
    from runtime.cli.main import main

    def broken(*args, **kwargs):
        raise cv2.error("Insufficient memory")

    monkeypatch.setattr(calibrate_cli, "save_image", broken)
    assert cv2.imwrite(str(tmp_path / "rocket.jpg"), photo("rocket"))
    assert main(["calibrate", str(tmp_path / "rocket.jpg"), str(tmp_path / "rocket.jpg"), "--draw",
                 str(tmp_path / "drawn"), "--no-progress"]) == 1
    out, err = capsys.readouterr()
    assert len(out.splitlines()) == 3 and err.count("Insufficient memory; not drawn") == 2
    assert err.strip().endswith("0 input(s) failed, 2 calibrated, 2 drawing(s) not written")


def test_shortened_drawing_names_keep_a_names_bytes():
    from runtime.cli.calibrate import NAME_BYTES, _short_stem

    latin = os.fsdecode(b"caf\xe9_" * 60)
    assert os.fsencode(_short_stem(latin)) == (b"caf\xe9_" * 60)[:NAME_BYTES]
    assert _short_stem("é" * 150) == "é" * 100 and _short_stem("short") == "short"


def test_an_image_whose_write_fails_at_close_leaves_no_file(tmp_path):
    # A small image fits the write buffer: the error comes at close (and NFS reports quotas there).
    code = ("import numpy as np, sys\nfrom runtime.pipeline.image import save_image\n"
            "try:\n    save_image(sys.argv[1], np.random.default_rng(0).integers(0, 255, (20, 20, 3), np.uint8))\n"
            "except OSError as e:\n    print('OSError', e.strerror)\n")
    res = subprocess.run([sys.executable, "-c", code, str(tmp_path / "small.png")], capture_output=True, text=True,
                         cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, preexec_fn=_file_size_limit(500))
    assert res.stdout.strip() == "OSError File too large", res.stderr
    assert not (tmp_path / "small.png").exists()


def test_options_the_run_would_not_read_are_refused_before_any_input(tmp_path, capsys):
    """A flag quietly ignored lets a user believe it took effect: each of these was accepted and had no
    effect. Each is now refused (exit 2, one line naming it) before the model or any input is opened: the
    model below does not exist and the photo is never read."""
    from runtime.cli.main import main

    image, model = str(tmp_path / "never-read.jpg"), str(tmp_path / "missing.onnx")
    refused = [
        ([image, "--selection", "official"], "--selection is for a network model"),
        ([image, "--protocol", "resize", "--threads", "2"], "--protocol and --threads are for a network model"),
        ([image, "--model", model, "--seed", "3"], "--seed draws the segments of --selection official"),
        ([image, "--model", model, "--selection", "longest", "--seed", "3"], "with --selection longest"),
        ([image, "--include-lines"], "--include-lines adds the segments to --json's objects"),
        ([image, "--actors", "2", "--part-rows", "8"], "--actors and --part-rows are for --ray runs"),
        ([image, "--no-ship-model"], "--no-ship-model is for --ray runs"),
        ([image, "--threads-per-actor", "1"], "--threads-per-actor is for --ray runs"),
        ([image, "--draw", ""], "--draw needs a folder name"),
    ]
    for args, cause in refused:
        assert main(["calibrate", *args, "--no-progress"]) == 2, args
        out, err = capsys.readouterr()
        assert out == "" and err.count("\n") == 1 and err.startswith(f"{PROG}: error: ") and cause in err, (args, err)
    # What they are for still runs: the seed with the official selection gets as far as the missing model.
    assert main(["calibrate", image, "--model", model, "--selection", "official", "--seed", "3",
                 "--no-progress"]) == 2
    assert "missing.onnx" in capsys.readouterr().err
    assert not (tmp_path / "never-read.jpg").exists()


def test_eval_refuses_options_the_run_would_not_read(tmp_path, capsys):
    from runtime.cli.main import main

    base = ["eval", "--dataset", "synthetic", "--root", str(tmp_path), "--out", str(tmp_path / "out")]
    for args, cause in ((["--model", "classical", "--selection", "official"], "--selection is for a network model"),
                        (["--model", "classical", "--threads", "1"], "--threads is for a network model"),
                        (["--model", "m.onnx", "--seeds", "0-2"], "--seeds draws the segments of --selection official"),
                        (["--model", "m.onnx", "--seed", "1"], "--seed draws the segments")):
        assert main(base + args) == 2, args
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and cause in err, (args, err)
    assert not (tmp_path / "out").exists()
