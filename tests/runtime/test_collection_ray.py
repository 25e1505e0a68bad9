"""Collection runs on Ray (local mode, 2 CPUs): same rows as the single-process CLI, faults, resume.

One Ray session serves the whole module (starting one costs seconds). The reference is
``sofi-edge calibrate --json`` itself, run in a subprocess on the same files.
"""
from __future__ import annotations

import gc
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

ray = pytest.importorskip("ray", reason="the ray extra (pip install 'sofi-edge[ray]') is not installed")

from runtime.collection.inputs import VIDEO_UNSUPPORTED, list_work                     # noqa: E402
from runtime.collection.ray_calibrate import calibrate_dataset, source_tree_env       # noqa: E402
from runtime.collection.results import TMP_PREFIX, read_table                         # noqa: E402
from runtime.collection.rows import error_row, result_row, row_to_record, rows_to_table  # noqa: E402
from runtime.errors import CollectionError, SofiEdgeError                            # noqa: E402
from tests.support import REPO                                                      # noqa: E402
from tests.support.photos import write_clip                                                # noqa: E402
from tests.support.runtime_models import perfect_outputs, toy_model                   # noqa: E402

N_IMAGES, BAD = 60, ("synth_000010b.jpg", "synth_000030b.png", "synth_000050b.jpg")
CAMERA = {k: v[0] for k, v in perfect_outputs("ctrlc", 4.0, -2.0, 300.0, 320, 240).items()
          if k in ("pred_zvp", "pred_fovy", "pred_hl")}


@pytest.fixture(scope="module")
def ray_session():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, runtime_env=source_tree_env())
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


@pytest.fixture(scope="module")
def collection(tmp_path_factory) -> Path:
    """60 renderer images (320x240 JPEG) with 3 unreadable files mixed in among them."""
    from runtime.evaluation.synth import sample

    folder = tmp_path_factory.mktemp("collection") / "images"
    folder.mkdir()
    for i in range(N_IMAGES):
        cv2.imwrite(str(folder / f"synth_{i:06d}.jpg"), sample(7, i, 320, 240).image)
    (folder / BAD[0]).write_text("not an image")
    (folder / BAD[1]).write_bytes(b"")
    (folder / BAD[2]).write_bytes((folder / "synth_000050.jpg").read_bytes()[:300])   # a truncated JPEG
    return folder


def cli(args: list, timeout: float = 180, env: dict | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO), **(env or {})}
    return subprocess.run([sys.executable, "-m", "runtime.cli", "calibrate", *map(str, args)], capture_output=True,
                          text=True, cwd=REPO, env=env, timeout=timeout)


def single_process(args: list) -> tuple[list[dict], str]:
    """The ``--json`` records (in output order) and stderr of today's single-process command."""
    res = cli([*args, "--json"])
    assert res.returncode == 1, res.stderr           # the unreadable files fail
    return [json.loads(line) for line in res.stdout.splitlines()], res.stderr


@pytest.fixture(scope="module")
def reference(collection):
    return single_process([collection])


@pytest.fixture(scope="module")
def classical_table(ray_session, collection, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "classical.parquet"
    summary = calibrate_dataset([collection], out=out, actors=2, batch_size=4, part_rows=16, progress=False)
    return summary, read_table(out)


def records(table) -> list[dict]:
    return [row_to_record(r) for r in table.to_pylist()]


def assert_same_as_single_process(table, reference, bad_names=BAD):
    """Row for row: the CLI's successes in its order, and a row with the error for each failure."""
    refs, stderr = reference
    recs = records(table)
    keys = [r["input"] for r in recs]
    assert len(keys) == len(set(keys)) == N_IMAGES + len(BAD)
    ok = [r for r in recs if r["error"] is None]
    assert [r["input"] for r in ok] == [r["input"] for r in refs]
    for got, want in zip(ok, refs):
        assert {k: v for k, v in got.items() if k not in ("index", "error", "error_type")} == want
    failed = {Path(r["input"]).name: r for r in recs if r["error"] is not None}
    assert set(bad_names) <= set(failed)
    assert len(failed) == len(keys) - len(refs)
    for name, r in failed.items():
        assert r["error"].split(";")[0] in stderr       # the CLI's message for that input
    for name in bad_names:
        assert failed[name]["error_type"] == "ImageReadError" and "not a readable image" in failed[name]["error"]
    assert [r["index"] for r in recs] == list(range(len(recs)))


# ------------------------------------------------------------------ no Ray needed

def test_row_round_trip_is_exact():
    from runtime.classical.calibrator import ClassicalCalibrator
    from runtime.evaluation.synth import sample

    cal = ClassicalCalibrator().calibrate(sample(7, 1, 320, 240).image)
    d = cal.to_dict(include_lines=True)
    row = result_row("a.jpg", 4, d)
    table = rows_to_table([row, error_row("b.jpg", 5, ValueError("b.jpg: bad"))])
    back = [row_to_record(r) for r in table.to_pylist()]
    assert {k: v for k, v in back[0].items() if k not in ("input", "index", "error", "error_type")} == d
    assert back[1] == {"input": "b.jpg", "index": 5, "error": "b.jpg: bad", "error_type": "ValueError"}
    assert len(json.loads(table.column("lines_detail")[0].as_py())["segments"]) == d["lines"]["count"]


def test_videos_and_missing_paths_are_error_rows(tmp_path):
    video = write_clip(tmp_path / "clip.avi", np.zeros((48, 64, 3), np.uint8), 1, size=(64, 48))
    image = tmp_path / "a.png"
    cv2.imwrite(str(image), np.zeros((8, 8, 3), np.uint8))
    items, failed = list_work([str(tmp_path / "missing.jpg"), str(video), str(image), str(image)])
    assert [w.key for w in items] == [str(image)]                       # listed twice, calibrated once
    assert [r["input"] for r in failed] == [str(tmp_path / "missing.jpg"), str(video)]
    assert "no such file or folder" in failed[0]["error"] and VIDEO_UNSUPPORTED in failed[1]["error"]


def test_without_the_extra_ray_says_what_to_install(tmp_path, collection):
    blocker = tmp_path / "blocked"
    (blocker / "ray").mkdir(parents=True)
    (blocker / "ray" / "__init__.py").write_text("raise ImportError('ray is blocked in this test')\n")
    env = {"PYTHONPATH": os.pathsep.join([str(blocker), str(REPO)])}
    res = cli([collection / "synth_000001.jpg", "--ray", "--out", tmp_path / "r.parquet"], env=env)
    assert res.returncode == 2 and "pip install 'sofi-edge[ray]'" in res.stderr
    res = cli([collection / "synth_000001.jpg", "--json"], env=env)             # without --ray: unchanged
    assert res.returncode == 0 and json.loads(res.stdout)["model"]["arch"] == "classical"


# ------------------------------------------------------------------ Ray, local mode

def test_ray_rows_equal_single_process_classical(classical_table, reference):
    summary, table = classical_table
    assert_same_as_single_process(table, reference)
    assert summary.computed == N_IMAGES + len(BAD) and summary.skipped == 0 and not summary.pending
    assert summary.failed_total == len(BAD) + N_IMAGES - len(reference[0]) and summary.duplicates == 0
    assert len(summary.parts) == 4                                      # 63 rows, 16 per part


def test_ray_rows_equal_single_process_with_a_model(ray_session, collection, tmp_path):
    model = toy_model(tmp_path / "toy.onnx", "ctrlc", camera=CAMERA)
    refs = single_process([collection, "--model", model, "--provider", "cpu"])
    out = tmp_path / "model.jsonl"                                      # the JSON Lines format
    summary = calibrate_dataset([collection], model, out=out, actors=2, batch_size=8, progress=False,
                                options={"providers": "cpu"})
    table = read_table(out)
    assert_same_as_single_process(table, refs)
    assert summary.failed_total == len(BAD)
    assert {r["model_file"] for r in table.to_pylist() if r["ok"]} == {str(model)}     # the user's path
    lines = [json.loads(x) for p in sorted(out.glob("part-*.jsonl")) for x in p.read_text().splitlines()]
    assert len(lines) == N_IMAGES + len(BAD) and {x["model"]["arch"] for x in lines if x["error"] is None} == {"ctrlc"}


def test_a_model_on_a_shared_path_is_not_shipped(ray_session, collection, tmp_path):
    model = toy_model(tmp_path / "toy.onnx", "ctrlc", camera=CAMERA)
    files = [collection / f"synth_{i:06d}.jpg" for i in range(4)]
    tables = []
    for ship in (False, True):
        out = tmp_path / f"ship_{ship}.parquet"
        calibrate_dataset(files, model, out=out, actors=1, ship_model=ship, progress=False)
        tables.append(read_table(out).to_pylist())
    assert tables[0] == tables[1] and all(r["ok"] and r["model_file"] == str(model) for r in tables[0])


def _map_workers() -> list:
    """Handles of the running Ray Data calibrator actors (held by the executor in this process)."""
    return [o for o in gc.get_objects() if isinstance(o, ray.actor.ActorHandle)
            and "CalibratorWorker" in o._ray_actor_creation_function_descriptor.class_name]


def test_an_actor_killed_mid_run(ray_session, collection, reference, tmp_path):
    """Ray restarts a killed actor and reruns its batch: one execution, every input exactly once."""
    killed = []
    gc.collect()
    earlier = {h._ray_actor_id for h in _map_workers()}         # handles of finished runs may linger

    def kill_one(summary):
        if not killed and summary.computed >= 4:
            handles = [h for h in _map_workers() if h._ray_actor_id not in earlier]
            assert handles
            ray.kill(handles[0], no_restart=False)
            killed.append(summary.computed)

    out = tmp_path / "killed.parquet"
    summary = calibrate_dataset([collection], out=out, actors=2, batch_size=4, part_rows=8,
                                progress=False, on_batch=kill_one)
    assert killed and killed[0] < N_IMAGES + len(BAD)
    assert not summary.pending and summary.attempts == 1
    assert_same_as_single_process(read_table(out), reference)          # every input exactly once


def test_the_only_actor_killed_for_good_restarts_the_execution(ray_session, collection, reference, tmp_path):
    """Ray Data cannot go on without its only actor: the execution fails and ours starts again on what is
    not written yet. The actor is killed as soon as it exists (from a watcher thread, not from a batch
    callback: on a loaded host the actor can finish every batch before the driver sees the first, and then
    its death no longer stops anything — seen in CI)."""
    import threading

    gc.collect()
    earlier = {h._ray_actor_id for h in _map_workers()}
    killed, done = [], threading.Event()

    def watch():
        while not done.is_set() and not killed:
            handles = [h for h in _map_workers() if h._ray_actor_id not in earlier]
            if handles:
                ray.kill(handles[0], no_restart=True)
                killed.append(handles[0]._ray_actor_id)
            time.sleep(0.01)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    out = tmp_path / "killed.parquet"
    try:
        summary = calibrate_dataset([collection], out=out, actors=1, batch_size=4, part_rows=8, progress=False)
    finally:
        done.set()
        watcher.join(5)
    assert killed
    assert not summary.pending and summary.attempts >= 2
    assert_same_as_single_process(read_table(out), reference)          # every input exactly once


def test_resume_recomputes_nothing_written(ray_session, collection, classical_table, tmp_path):
    out = tmp_path / "resumed.parquet"

    def interrupt(summary):
        if len(summary.parts) >= 2:
            raise KeyboardInterrupt       # as Ctrl-C would, mid-run

    with pytest.raises(KeyboardInterrupt):
        calibrate_dataset([collection], out=out, actors=2, batch_size=4, part_rows=8, progress=False,
                          on_batch=interrupt)
    first = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in out.glob("part-*.parquet")}
    done = set(read_table(out).column("input").to_pylist())
    assert 16 <= len(done) < N_IMAGES
    (out / f"{TMP_PREFIX}part-crashed.parquet").write_bytes(b"half a part")   # what a crash mid-write leaves

    summary = calibrate_dataset([collection], out=out, actors=2, batch_size=4, part_rows=8, progress=False)
    assert summary.skipped == len(done) and summary.computed == N_IMAGES + len(BAD) - len(done)
    for part, (mtime, data) in first.items():                         # written parts untouched
        assert part.stat().st_mtime_ns == mtime and part.read_bytes() == data
    new_keys = {k for p in summary.parts for k in read_table_part(p)}
    assert not new_keys & done and len(new_keys) == summary.computed
    assert not list(out.glob(TMP_PREFIX + "*"))
    assert read_table(out).to_pylist() == classical_table[1].to_pylist()   # = the uninterrupted run


def read_table_part(part: Path) -> list[str]:
    import pyarrow.parquet as pq
    return pq.read_table(part, columns=["input"]).column("input").to_pylist()


def test_cli_killed_then_rerun(ray_session, collection, classical_table, tmp_path):
    """A real crash: the CLI (joining this cluster by address) is SIGKILLed after its first part."""
    out = tmp_path / "cli.parquet"
    args = [collection, "--ray", ray_session, "--out", out, "--actors", "1", "--batch-size", "2", "--part-rows", "6"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "runtime.cli", "calibrate", *map(str, args)], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not list(out.glob("part-*.parquet")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    done = set(read_table(out).column("input").to_pylist())
    assert 0 < len(done) < N_IMAGES, proc.stderr.read()
    res = cli(args)
    assert res.returncode == 1, res.stderr                              # the unreadable files
    failed = classical_table[0].failed_total
    assert f"{len(done)} already done (skipped)" in res.stderr and f"{failed} input(s) failed" in res.stderr
    assert read_table(out).to_pylist() == classical_table[1].to_pylist()


def test_a_dataset_of_image_bytes(ray_session, collection, classical_table, tmp_path):
    ds = ray.data.read_binary_files(str(collection), include_paths=True)
    out = tmp_path / "bytes.parquet"
    summary = calibrate_dataset(ds, out=out, actors=1, batch_size=4, progress=False)
    got = {r["input"]: r for r in read_table(out).to_pylist()}
    want = {r["input"]: r for r in classical_table[1].to_pylist()}
    assert set(got) == set(want) and summary.computed == len(want)
    for key, row in got.items():
        assert row["index"] is None
        assert {k: v for k, v in row.items() if k != "index"} == {k: v for k, v in want[key].items() if k != "index"}
    with pytest.raises(CollectionError, match="needs a 'path' column"):
        calibrate_dataset(ray.data.from_items([{"file": "a.jpg"}]), out=tmp_path / "nopath.parquet", progress=False)


def test_resuming_with_another_calibrator_is_refused(ray_session, collection, classical_table, tmp_path):
    model = toy_model(tmp_path / "toy.onnx", "ctrlc", camera=CAMERA)
    with pytest.raises(CollectionError, match="another run configuration"):
        calibrate_dataset([collection], model, out=classical_table[0].out, progress=False)


def test_resuming_with_another_camera_is_refused_and_the_same_one_is_recognised(ray_session, collection,
                                                                                classical_table):
    from runtime.collection.ray_calibrate import _Model

    with pytest.raises(CollectionError, match=r"differs in options"):
        calibrate_dataset([collection], out=classical_table[0].out, options={"principal_point": (300.0, 200.0)},
                          progress=False)
    # The identity holds the camera as the folder's JSON reads it back, so the same camera resumes.
    model = _Model(ray, None, {}, False)
    identity = model.identity({"focal_px": 500.0, "principal_point": (300.0, 200.0), "focal_sigma": 0.125}, False)
    assert json.loads(json.dumps(identity)) == identity
    assert identity["options"] == {"focal_px": 500.0, "focal_sigma": 0.125, "principal_point": [300.0, 200.0],
                                   "exif": True}
    # numpy values, as an API caller may pass them, give the same identity
    assert model.identity({"focal_px": np.float32(500.0), "principal_point": np.array([300, 200]),
                           "focal_sigma": np.float64(0.125)}, False) == identity
    # options given as None (their defaults) are recorded as null, not refused
    assert model.identity({"focal_px": None, "focal_sigma": None}, False)["options"] == {"focal_px": None,
                                                                                         "focal_sigma": None,
                                                                                         "exif": True}
    # a focal held and the same focal as a prior are different runs
    assert model.identity({"focal_px": 500.0}, False) != model.identity({"focal_px": 500.0, "focal_sigma": 0.1}, False)
    # the EXIF prior is always recorded: the default spelled out is the same run, off is another, and a folder
    # written before it was read (no "exif" key) is not resumed with it
    assert model.identity({"exif": True}, False) == model.identity({}, False) == model.identity({"exif": None}, False)
    assert model.identity({"exif": False}, False)["options"] == {"exif": False} != model.identity({}, False)["options"]


def test_the_lazy_dataset_of_rows(ray_session, collection, reference):
    from runtime.collection.ray_calibrate import calibration_dataset

    ds = calibration_dataset([collection / "synth_000001.jpg", collection / "missing.jpg"], actors=1)
    rows = {r["input"]: r for r in ds.take_all()}
    assert set(rows) == {str(collection / "synth_000001.jpg"), str(collection / "missing.jpg")}
    assert "no such file or folder" in rows[str(collection / "missing.jpg")]["error"]
    want = next(r for r in reference[0] if r["input"].endswith("synth_000001.jpg"))
    got = row_to_record(rows[str(collection / "synth_000001.jpg")])
    assert {k: v for k, v in got.items() if k not in ("index", "error", "error_type")} == want


def test_a_name_that_is_not_utf8_is_its_own_error_row(ray_session, collection, tmp_path):
    # Parquet strings are UTF-8: such a name reached the worker and made its whole batch fail at the table,
    # so every input of it was left without a row, run after run. Now it is an error row from the driver.
    folder = tmp_path / "names"
    folder.mkdir()
    for name in (b"a.jpg", b"b\xff.jpg", b"c\nd.jpg"):
        (folder / os.fsdecode(name)).write_bytes((collection / "synth_000001.jpg").read_bytes())
    summary = calibrate_dataset([folder], out=tmp_path / "names.parquet", actors=1, batch_size=3, progress=False)
    assert (summary.computed, summary.failed, summary.pending) == (3, 1, [])
    rows = {r["input"]: r for r in read_table(summary.out).to_pylist()}
    odd = f"{folder}/b\\xff.jpg (name not UTF-8)"
    assert sorted(rows) == [f"{folder}/a.jpg", odd, f"{folder}/c\nd.jpg"]
    assert rows[odd]["error"] == (f"{folder}/b\\xff.jpg: its name is not valid UTF-8, which the results' input "
                                  "column (Parquet strings, JSON) cannot hold; rename the file, or calibrate it "
                                  "without --ray")
    assert rows[f"{folder}/a.jpg"]["ok"] and rows[f"{folder}/c\nd.jpg"]["ok"]
    # A real name that reads like the shown bytes is another input (it was dropped as the same key).
    (folder / "b\\xff.jpg").write_bytes((collection / "synth_000001.jpg").read_bytes())
    items, failed = list_work([folder])
    assert [w.key for w in items] == [f"{folder}/a.jpg", f"{folder}/b\\xff.jpg", f"{folder}/c\nd.jpg"]
    assert [r["input"] for r in failed] == [f"{folder}/b\\xff.jpg (name not UTF-8)"]
    # Two names that are not UTF-8 and print alike (a backslash in one) are two keys.
    (folder / os.fsdecode(b"\xfe\\xff.jpg")).write_bytes(b"x")
    (folder / os.fsdecode(b"\xfe\xff.jpg")).write_bytes(b"x")
    assert len({r["input"] for r in list_work([folder])[1]}) == 3
    # Such a name on the command line: Ray records the command line as UTF-8, and ray.init failed naming the
    # cluster; now the cause is named before Ray starts, and its folder is the way round.
    res = cli([folder / "a.jpg", folder / os.fsdecode(b"b\xff.jpg"), "--ray", ray_session, "--out",
               tmp_path / "cli.parquet"])
    assert res.returncode == 2 and f"the argument {folder}/b\\xff.jpg is not valid UTF-8" in res.stderr, res.stderr
    with pytest.raises(CollectionError, match=r"the model's name .*m\\xff.onnx is not valid UTF-8"):
        calibrate_dataset([folder], tmp_path / os.fsdecode(b"m\xff.onnx"), out=tmp_path / "m.parquet",
                          progress=False)


def test_a_model_that_cannot_run_stops_the_run_and_writes_no_row(ray_session, collection, tmp_path):
    # As without --ray (exit 2): before, every input was written as failed and never retried on a resume.
    from runtime.errors import ModelRunError
    from tests.support.runtime_models import model_with_head_sliced

    broken = model_with_head_sliced(tmp_path / "broken.onnx", "pred_zvp", 2, 1)
    out = tmp_path / "broken.jsonl"
    images = [collection / f"synth_{i:06d}.jpg" for i in range(3)]
    with pytest.raises(ModelRunError, match=rf"^{broken}: output 'pred_zvp' is float32\[1, 2\], the decoder needs"):
        calibrate_dataset(images, broken, out=out, actors=1, batch_size=1, progress=False)
    assert not list(out.glob("part-*"))
    res = cli([*images, "--model", broken, "--ray", ray_session, "--out", tmp_path / "cli.jsonl"])
    assert res.returncode == 2 and "output 'pred_zvp' is float32[1, 2]" in res.stderr, res.stderr[-2000:]
    # The mended model computes them, as the docs promise (the folder's record of the broken one held no row,
    # yet it was refused as "another run configuration").
    toy_model(broken, "ctrlc", camera=CAMERA)
    summary = calibrate_dataset(images, broken, out=out, actors=1, batch_size=1, progress=False)
    assert summary.computed == 3 and summary.failed == 0
    assert json.loads((out / "_sofi_edge_run.json").read_text())["model_sha256"] == hashlib.sha256(
        broken.read_bytes()).hexdigest()


def test_numpy_integers_are_counts_too(ray_session, collection, tmp_path):
    summary = calibrate_dataset([collection / "synth_000001.jpg"], out=tmp_path / "o.parquet", progress=False,
                                batch_size=np.int64(2), part_rows=np.int32(4), actors=1)
    assert summary.computed == 1


@pytest.mark.parametrize("option, value, cause", [("batch_size", 0, r"batch size \(0\) must be an integer >= 1"),
                                                  ("batch_size", 2.0, r"batch size \(2.0\) must be an integer"),
                                                  ("part_rows", 0, r"rows per part \(0\) must be an integer >= 1"),
                                                  ("max_pixels", -1, r"max_pixels must be a pixel count"),
                                                  ("threads_per_actor", 0, r"threads per actor \(0\) must be >= 1"),
                                                  ("gpus_per_actor", -1, r"GPUs per actor \(-1\) must be a number"),
                                                  ("gpus_per_actor", float("nan"), r"GPUs per actor \(nan\)")])
def test_ray_options_out_of_range_are_refused_before_the_folder_is_made(ray_session, collection, tmp_path,
                                                                         option, value, cause):
    with pytest.raises(SofiEdgeError, match=cause):          # CollectionError; max_pixels: InvalidOptionError
        calibrate_dataset([collection / "synth_000001.jpg"], out=tmp_path / "o.parquet", progress=False,
                          **{option: value})
    assert not (tmp_path / "o.parquet").exists()


def test_a_crafted_output_folder_is_refused_not_followed(ray_session, collection, tmp_path):
    # The folder's lock and record must be regular files (a FIFO hung the run, a link to /dev/zero filled the
    # memory), the record a JSON object, a part's keys strings; a folder named like a stale part is left.
    image = collection / "synth_000001.jpg"
    out = tmp_path / "o.jsonl"
    out.mkdir()
    os.mkfifo(out / ".sofi_edge.lock")
    with pytest.raises(CollectionError, match=r"\.sofi_edge\.lock cannot be opened \(No such device or address\)"):
        calibrate_dataset([image], out=out, progress=False)
    (out / ".sofi_edge.lock").unlink()
    for make, cause in ((lambda p: os.mkfifo(p), "is not a regular file"),
                        (lambda p: p.symlink_to("/dev/zero"), "cannot be opened"),
                        (lambda p: p.write_text("5"), "holds a JSON int, not the record sofi-edge writes"),
                        (lambda p: p.write_text("[]"), "holds a JSON list")):
        make(out / "_sofi_edge_run.json")
        with pytest.raises(CollectionError, match=cause):
            calibrate_dataset([image], out=out, progress=False)
        (out / "_sofi_edge_run.json").unlink()
    (out / "_sofi_edge_run.json").write_text("[" * 60000)         # json.loads: RecursionError
    with pytest.raises(CollectionError, match="_sofi_edge_run.json is unreadable"):
        calibrate_dataset([image], out=out, progress=False)
    (out / "_sofi_edge_run.json").unlink()
    # Whatever sits at a temporary name is removed, not written through: a FIFO hung the write, a link
    # to a file outside was overwritten with the record.
    victim = tmp_path / "victim.txt"
    victim.write_text("mine")
    os.mkfifo(out / (TMP_PREFIX + "_sofi_edge_run.json"))
    (out / (TMP_PREFIX + "x")).mkdir()
    summary = calibrate_dataset([image], out=out, progress=False)
    assert summary.computed == 1 and (out / (TMP_PREFIX + "x")).is_dir()
    fresh = tmp_path / "fresh.jsonl"
    fresh.mkdir()
    (fresh / (TMP_PREFIX + "_sofi_edge_run.json")).symlink_to(victim)
    assert calibrate_dataset([image], out=fresh, progress=False).computed == 1
    assert victim.read_text() == "mine" and not (fresh / "_sofi_edge_run.json").is_symlink()
    assert json.loads((fresh / "_sofi_edge_run.json").read_text())["calibrator"] == "classical"
    # A JSON Lines part is read a line at a time, each at most 16 MiB (400 MB of one line took 815 MB).
    with open(out / "part-zzz.jsonl", "wb") as fh:
        fh.truncate((1 << 24) + 10)
    with pytest.raises(CollectionError, match="part-zzz.jsonl is unreadable \\(a line longer than 16777216"):
        calibrate_dataset([image], out=out, progress=False)
    (out / "part-zzz.jsonl").unlink()
    part = next(out.glob("part-*.jsonl"))
    record = json.loads(part.read_text())
    part.write_text(json.dumps({**record, "input": ["x"]}) + "\n")
    with pytest.raises(CollectionError, match=rf"part file {part} holds a row whose 'input' is no string"):
        calibrate_dataset([image], out=out, progress=False)


@pytest.mark.parametrize("fmt", ["parquet", "jsonl"])
def test_a_part_larger_than_any_run_writes_is_refused_before_it_is_read(fmt, tmp_path, monkeypatch):
    # A 27 KB zstd part of 1M rows took 592 MB to scan: its uncompressed size (Parquet's metadata) or its
    # length (JSON Lines) is checked first.
    from runtime.collection import results

    folder = results.ResultsFolder(tmp_path / f"o.{fmt}")
    folder.open({"version": 1})
    part = folder.write_part([error_row(f"img{i}.jpg", i, "bad", "ImageReadError") for i in range(50)], "part-a")
    folder.close()
    assert len(folder.scan()[0]) == 50
    monkeypatch.setattr(results, "MAX_PART_BYTES", 100)
    with pytest.raises(CollectionError, match=rf"part file {part} is unreadable \(it (holds \d+ bytes uncompressed|is "
                                              r"over 100 bytes), more than a part's"):
        folder.scan()


CRASH_HOOK = """import os
if os.environ.get("SOFI_EDGE_TEST_CRASH"):
    import runtime.pipeline.image as image
    _load = image.load_bgr
    def load_bgr(path, *args, **kwargs):
        if "CRASH" in str(path):
            os._exit(3)              # the worker process dies on this input, as a native crash would
        return _load(path, *args, **kwargs)
    image.load_bgr = load_bgr
"""


def test_an_input_that_crashes_its_worker_every_time_gets_its_row_and_loses_no_other(collection, tmp_path):
    # Ray Data aborted the execution at the first failed task, and the tasks queued beside the crash on the
    # same actor died with it: every input behind it stayed without a row, on every rerun. Now the inputs
    # left run alone, one task at a time; the one that kills its worker each time gets a WorkerCrashed row.
    # --max-pixels holds under --ray too (it was not passed to the workers).
    hook, folder = tmp_path / "hook", tmp_path / "in"
    hook.mkdir()
    folder.mkdir()
    (hook / "sitecustomize.py").write_text(CRASH_HOOK)
    for i in range(4):
        os.link(collection / f"synth_{i:06d}.jpg", folder / f"a{i}.jpg")
    os.link(collection / "synth_000005.jpg", folder / "a1_CRASH.jpg")
    big = cv2.resize(cv2.imread(str(collection / "synth_000006.jpg")), (640, 480))
    cv2.imwrite(str(folder / "big.jpg"), big)
    out = tmp_path / "o.parquet"
    args = [folder, "--ray", "local", "--out", out, "--actors", "1", "--batch-size", "2", "--no-progress",
            "--max-pixels", "100000"]
    env = {"PYTHONPATH": os.pathsep.join([str(hook), str(REPO)]), "SOFI_EDGE_TEST_CRASH": "1"}
    res = cli(args, timeout=400, env=env)
    assert res.returncode == 1, res.stderr
    assert "1 input(s) failed their task every time" in res.stderr
    rows = {Path(r["input"]).name: r for r in read_table(out).to_pylist()}
    assert sorted(rows) == ["a0.jpg", "a1.jpg", "a1_CRASH.jpg", "a2.jpg", "a3.jpg", "big.jpg"]
    assert rows["a1_CRASH.jpg"]["error_type"] == "WorkerCrashed" and "its task failed each of the 3 times" in \
        rows["a1_CRASH.jpg"]["error"]
    assert rows["big.jpg"]["error_type"] == "InputTooLargeError" and "over the limit of 0.1 MP" in rows["big.jpg"]["error"]
    assert all(rows[f"a{i}.jpg"]["ok"] for i in range(4))
    again = cli(args, timeout=400, env=env)          # nothing left to do: the crash is not retried forever
    assert again.returncode == 1 and "0 row(s) calibrated" in again.stderr and "6 already done" in again.stderr


def test_an_output_folder_that_cannot_be_written_is_a_clear_error(ray_session, collection, tmp_path):
    # A file where a parent folder should be gave a NotADirectoryError traceback (exit 1).
    blocker = tmp_path / "file.jpg"
    blocker.write_bytes(b"x")
    with pytest.raises(CollectionError, match=r"cannot create the output folder .*file.jpg/o.parquet \(Not a directory\)"):
        calibrate_dataset([collection / "synth_000001.jpg"], out=blocker / "o.parquet", progress=False)


def test_a_part_that_cannot_be_written_is_named_once_and_the_earlier_parts_are_kept(tmp_path):
    # A full disk (a file-size limit: Python ignores SIGXFSZ, so the write fails with EFBIG) raised an OSError
    # traceback, and the driver's final flush raised it again, chained.
    import resource

    from runtime.collection.results import PartWriter, ResultsFolder

    folder = ResultsFolder(tmp_path / "o.jsonl")
    folder.open({"calibrator": "test"})
    writer = PartWriter(folder, set(), part_rows=2)
    writer.add([error_row("a.jpg", 0, "bad"), error_row("b.jpg", 1, "bad")])      # one part written
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (64, hard))
    try:
        with pytest.raises(CollectionError, match=r"cannot write a part of 2 row\(s\) to .*\(File too large\); "
                                                  r"the parts written before are kept"):
            writer.add([error_row("c.jpg", 2, "x" * 100), error_row("d.jpg", 3, "bad")])
        writer.flush()                                   # the run is ending: nothing is tried again
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    folder.close()
    assert [r["input"] for r in read_table(tmp_path / "o.jsonl").to_pylist()] == ["a.jpg", "b.jpg"]
    assert not [p for p in (tmp_path / "o.jsonl").iterdir() if p.name.startswith(TMP_PREFIX)]


def test_a_cluster_address_where_nothing_answers_is_refused_at_once(tmp_path):
    # ray.init waited on it for minutes.
    start = time.monotonic()
    res = cli([tmp_path, "--ray", "127.0.0.1:1", "--out", tmp_path / "o.parquet"], timeout=120)
    assert res.returncode == 2 and "cannot join the Ray cluster at '127.0.0.1:1': nothing answers there" in res.stderr
    assert time.monotonic() - start < 60
    # The same address in RAY_ADDRESS, with a bare --ray (Ray's discovery reads it): that waited for ever.
    start = time.monotonic()
    res = cli([tmp_path, "--ray", "--out", tmp_path / "e.parquet"], timeout=120, env={"RAY_ADDRESS": "127.0.0.1:1"})
    assert res.returncode == 2 and res.stderr.strip().splitlines()[-1].startswith(
        "sofi-edge calibrate: error: cannot join the Ray cluster at '127.0.0.1:1' (RAY_ADDRESS): nothing answers")
    assert time.monotonic() - start < 60


def test_relative_inputs_resume_only_from_the_folder_they_were_given_in(ray_session, tmp_path, monkeypatch):
    # A row is found again by its input's path as given: run from another folder, photos/x.jpg was another
    # file, and the first folder's row was taken as its result.
    for name in ("A", "B"):
        (tmp_path / name / "photos").mkdir(parents=True)
        (tmp_path / name / "photos" / "x.jpg").write_bytes(b"not an image")
        (tmp_path / name / "photos" / "y.jpg").write_bytes(b"not an image either")
    out = tmp_path / "o.parquet"
    record = out / "_sofi_edge_run.json"

    def run(inputs, folder=out):
        summary = calibrate_dataset(inputs, out=folder, actors=1, progress=False)
        return summary.skipped, summary.computed

    monkeypatch.chdir(tmp_path / "A")
    assert run(["photos/x.jpg"]) == (0, 1)
    assert json.loads(record.read_text())["cwd"] == str(tmp_path / "A")
    monkeypatch.chdir(tmp_path / "B")
    with pytest.raises(CollectionError, match=r"holds results of inputs given relative to .*A, and this run's are "
                                              r"relative to .*B .* Run from .*A, give absolute paths"):
        run(["photos"])
    # Absolute inputs mean the same files from anywhere (refused before: "differs in cwd", even in A itself),
    # and /…/A/photos/x.jpg is the photos/x.jpg the folder holds: not calibrated, nor written, twice.
    assert run([str(tmp_path / "A" / "photos")]) == (1, 1)
    assert sorted(r["input"] for r in read_table(out).to_pylist()) == sorted(
        ["photos/x.jpg", str(tmp_path / "A" / "photos" / "y.jpg")])
    # A folder that held absolute inputs only (no cwd): its first relative run records where it ran, so a
    # later relative run from elsewhere is refused (both were taken, and B's photos got A's rows).
    monkeypatch.chdir(tmp_path)
    out2 = tmp_path / "abs.parquet"
    assert run([str(tmp_path / "A" / "photos" / "x.jpg")], out2) == (0, 1)
    assert "cwd" not in json.loads((out2 / "_sofi_edge_run.json").read_text())
    monkeypatch.chdir(tmp_path / "A")
    assert run(["photos"], out2) == (1, 1)
    assert json.loads((out2 / "_sofi_edge_run.json").read_text())["cwd"] == str(tmp_path / "A")
    monkeypatch.chdir(tmp_path / "B")
    with pytest.raises(CollectionError, match="holds results of inputs given relative to"):
        run(["photos"], out2)
    # A folder written before the working directory was recorded resumes as the same run, and records it.
    monkeypatch.chdir(tmp_path / "A")
    held = json.loads(record.read_text())
    del held["cwd"]
    record.write_text(json.dumps(held))
    assert run(["photos"]) == (2, 0)
    assert json.loads(record.read_text())["cwd"] == str(tmp_path / "A")
    # A folder that holds no row yet (its run stopped on a broken model) takes the next run's record, cwd too.
    monkeypatch.chdir(tmp_path / "B")
    empty = tmp_path / "empty.parquet"
    empty.mkdir()
    (empty / "_sofi_edge_run.json").write_text(json.dumps({**held, "cwd": str(tmp_path / "A")}))
    assert run(["photos"], empty) == (0, 2)
    assert json.loads((empty / "_sofi_edge_run.json").read_text())["cwd"] == str(tmp_path / "B")


def test_a_datasets_relative_paths_tie_the_folder_to_where_they_ran(ray_session, tmp_path, monkeypatch):
    # A Dataset's paths are known only as it runs: absolute ones resume from anywhere; the first relative one
    # records the working directory, and a later Dataset from elsewhere is refused.
    for name in ("A", "B"):
        (tmp_path / name / "photos").mkdir(parents=True)
        (tmp_path / name / "photos" / "x.jpg").write_bytes(b"not an image")
    out = tmp_path / "d.parquet"
    items = [{"path": str(tmp_path / "A" / "photos" / "x.jpg")}]
    monkeypatch.chdir(tmp_path / "A")
    assert calibrate_dataset(ray.data.from_items(items), out=out, actors=1, progress=False).computed == 1
    monkeypatch.chdir(tmp_path / "B")
    assert calibrate_dataset(ray.data.from_items(items), out=out, actors=1, progress=False).skipped == 1
    assert "cwd" not in json.loads((out / "_sofi_edge_run.json").read_text())
    assert calibrate_dataset(ray.data.from_items([{"path": "photos/x.jpg"}]), out=out, actors=1,
                             progress=False).computed == 1
    assert json.loads((out / "_sofi_edge_run.json").read_text())["cwd"] == str(tmp_path / "B")
    monkeypatch.chdir(tmp_path / "A")
    with pytest.raises(CollectionError, match="holds results of inputs given relative to"):
        calibrate_dataset(ray.data.from_items(items), out=out, actors=1, progress=False)


def test_a_folder_of_the_previous_record_version_resumes_with_what_it_did_not_record(tmp_path):
    # Version 1 recorded no engine, precision or pixel limit: its folders resume with them (and record them).
    from runtime.collection.ray_calibrate import RECORD_VERSION, as_older_record, comparable_identity
    from runtime.collection.results import ResultsFolder

    out = tmp_path / "o.jsonl"
    old = {"version": 1, "calibrator": "model", "model_sha256": "ab", "options": {"protocol": "crop"},
           "include_lines": False}
    out.mkdir()
    (out / "_sofi_edge_run.json").write_text(json.dumps(old))
    (out / "part-x-000000.jsonl").write_text("")
    now = {**old, "version": RECORD_VERSION, "options": {"protocol": "crop", "engine": "openvino"},
           "max_pixels": 100_000}
    folder = ResultsFolder(out)
    folder.open(now, comparable_identity, False, as_older_record)
    folder.close()
    assert json.loads((out / "_sofi_edge_run.json").read_text()) == now
    folder = ResultsFolder(out)
    with pytest.raises(CollectionError, match=r"differs in options") as refused:   # recorded now: refused
        folder.open({**now, "options": {"protocol": "crop"}}, comparable_identity, False, as_older_record)
    # The refused folder is not left locked, though the error (and its frames) are still held here.
    again = ResultsFolder(out)
    again.open(now, comparable_identity, False, as_older_record)
    again.close()
    assert refused.value is not None


def test_a_folder_written_with_a_seed_the_deterministic_selection_ignored_resumes_without_it(tmp_path):
    """The CLI took `--model M --seed 7` with the default selection "longest" (which draws nothing) and
    recorded seed 7; it now refuses that seed, so such a folder must resume with the seed left out. With
    the "official" selection the seed decides the rows, and another one is still refused."""
    from runtime.collection.ray_calibrate import comparable_identity
    from runtime.collection.results import ResultsFolder

    def identity(selection: str, seed: int) -> dict:
        return {"version": 1, "calibrator": "model", "model_sha256": "ab" * 32, "include_lines": False,
                "options": {"lines": "auto", "protocol": "crop", "selection": selection, "seed": seed}}

    for selection, resumes in (("longest", True), ("official", False)):
        out = tmp_path / f"{selection}.jsonl"
        first = ResultsFolder(out)
        first.open(identity(selection, 7), comparable_identity)
        first.close()
        (out / "part-x-000000.jsonl").write_text("")         # it holds rows (a folder without any starts afresh)
        again = ResultsFolder(out)
        if resumes:
            again.open(identity(selection, 0), comparable_identity)
            again.close()
        else:
            with pytest.raises(CollectionError, match=r"another run configuration \(differs in options\)"):
                again.open(identity(selection, 0), comparable_identity)
        assert json.loads((out / "_sofi_edge_run.json").read_text())["options"]["seed"] == 7   # the record is kept


def test_a_dataset_leaves_a_cpu_for_its_own_tasks(ray_session, collection, tmp_path):
    # With every CPU held by an actor (the default), the Dataset's read tasks never ran: the run hung.
    (tmp_path / "in").mkdir()
    for i in range(3):
        os.link(collection / f"synth_{i:06d}.jpg", tmp_path / "in" / f"a{i}.jpg")
    ds = ray.data.read_binary_files(str(tmp_path / "in"), include_paths=True)
    summary = calibrate_dataset(ds, out=tmp_path / "d.parquet", progress=False)
    assert summary.computed == 3 and summary.complete
    with pytest.raises(CollectionError, match=r"2 actor\(s\) × 1 thread\(s\) need 2 CPUs and the Dataset's read "
                                              r"tasks 1 more, but the Ray cluster has 2"):
        calibrate_dataset(ds, out=tmp_path / "d2.parquet", actors=2, progress=False)


def test_the_engine_and_the_pixel_limit_are_part_of_what_a_folder_resumes_with(ray_session, collection, tmp_path):
    # Both were left out: a folder took rows of two engines, or of two pixel limits (some inputs refused).
    model = toy_model(tmp_path / "toy.onnx", "ctrlc", camera=CAMERA)
    images = [collection / f"synth_{i:06d}.jpg" for i in range(2)]
    out = tmp_path / "e.parquet"
    calibrate_dataset(images[:1], model, out=out, actors=1, options={"engine": "onnxruntime"}, progress=False)
    assert json.loads((out / "_sofi_edge_run.json").read_text())["options"]["engine"] == "onnxruntime"
    with pytest.raises(CollectionError, match=r"differs in options"):
        calibrate_dataset(images, model, out=out, actors=1, options={"engine": "openvino"}, progress=False)
    assert calibrate_dataset(images, model, out=out, actors=1, options={"engine": "onnxruntime"},
                             progress=False).computed == 1
    out = tmp_path / "p.parquet"
    calibrate_dataset(images[:1], out=out, actors=1, max_pixels=100_000, progress=False)
    with pytest.raises(CollectionError, match=r"differs in max_pixels"):
        calibrate_dataset(images, out=out, actors=1, progress=False)
    # The defaults are not recorded: folders written before resume as they did.
    calibrate_dataset(images[:1], model, out=tmp_path / "d.parquet", actors=1, progress=False)
    record = json.loads((tmp_path / "d.parquet" / "_sofi_edge_run.json").read_text())
    assert "engine" not in record["options"] and "max_pixels" not in record


def test_a_provider_the_workers_lack_is_one_line_and_exit_2(ray_session, collection, tmp_path):
    # The model was probed on the driver's CPU only: each actor died in its constructor, Ray retried it as a
    # crash, and the run printed hundreds of lines of tracebacks, then exit 1 and "rerun to retry".
    import onnxruntime as ort

    model = toy_model(tmp_path / "toy.onnx", "ctrlc", camera=CAMERA)
    providers = ["DmlExecutionProvider"]                   # known to onnxruntime, never built on Linux
    with pytest.raises(SofiEdgeError, match=r"^on a Ray worker: provider\(s\) \['DmlExecutionProvider'\] were "
                                            r"requested but this onnxruntime"):
        calibrate_dataset([collection / "synth_000000.jpg"], model, out=tmp_path / "o.parquet", actors=1,
                          options={"providers": providers}, progress=False)
    assert not list((tmp_path / "o.parquet").glob("part-*"))
    if "CUDAExecutionProvider" not in ort.get_available_providers():
        res = cli([collection / "synth_000000.jpg", "--model", model, "--provider", "cuda", "--ray", ray_session,
                   "--out", tmp_path / "c.parquet"])
        assert res.returncode == 2, res.stderr[-3000:]
        assert res.stderr.strip().splitlines()[-1].startswith("sofi-edge calibrate: error: on a Ray worker: CUDA was "
                                                              "requested but this onnxruntime"), res.stderr[-3000:]
        assert "Traceback" not in res.stderr


def test_the_summary_says_when_a_run_stopped_before_every_input_had_a_row(tmp_path):
    from runtime.collection.progress import Summary

    stopped = Summary(out=tmp_path, total=1, skipped=0, computed=1, complete=False, attempts=3)
    assert stopped.line().endswith("; the run stopped before every input had a row (rerun the same command to "
                                   "finish it), 2 restart(s) after worker failures")
    assert "stopped" not in Summary(out=tmp_path, total=1, skipped=0, computed=1, complete=True).line()


def test_an_error_while_making_a_row_is_that_inputs_row_not_a_crash(collection, tmp_path):
    # An exception in making a row failed the whole task: Ray retried it and the run recorded a worker that
    # died ("a crash in a native library") for every input of the batch, the cause only in Ray's logs.
    from runtime.collection.worker import CalibratorWorker

    class Faulty(CalibratorWorker):
        def _row(self, key, index, result):
            if key.endswith("1.jpg"):
                raise KeyError("horizon_points")
            return super()._row(key, index, result)

    worker = Faulty(None, None, 1, {}, False)
    paths = np.array([str(collection / f"synth_00000{i}.jpg") for i in range(3)], dtype=object)
    rows = worker({"input": paths, "index": np.arange(3), "path": paths}).to_pylist()
    assert [r["ok"] for r in rows] == [True, False, True]
    assert rows[1]["error_type"] == "KeyError" and rows[1]["error"] == (
        f"{paths[1]}: its row could not be made (KeyError: 'horizon_points')")
