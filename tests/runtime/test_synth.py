"""The synthetic street renderer: exact ground truth, written in the GSV layout, and images that agree with it."""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from runtime.evaluation import metrics as M
from runtime.evaluation import synth
from runtime.evaluation.datasets import GroundTruth, read_dataset, read_segments
from runtime.pipeline.lines import detect_segments

SEED = 11


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Three non-square images (so W/H mix-ups show) written by ``write_dataset``."""
    root = tmp_path_factory.mktemp("synth")
    stats = synth.write_dataset(root, 3, seed=SEED, width=400, height=300)
    return root, stats


def _csv_vps(gt, width, height) -> np.ndarray:
    """Homogeneous pixel VPs ``[3, 3]`` (world x, y, z) from the CSV alone: hvp1, the official zvp, hvp2."""
    up, f_n, _ = gt.camera(width, height)
    s = min(width, height) / 2
    zvp = M.gt_zvp(up, f_n)                                    # normalised, third coordinate 1
    zvp_px = np.array([s * zvp[0] + width / 2 * zvp[2], s * zvp[1] + height / 2 * zvp[2], zvp[2]])
    return np.array([[*gt.hvps[0], 1.0], zvp_px, [*gt.hvps[1], 1.0]])


def _angle_to_vp(p: np.ndarray, q: np.ndarray, vp: np.ndarray) -> np.ndarray:
    """Degrees between segments ``p→q`` ``[N, 2]`` and the lines from their midpoints to the homogeneous ``vp``."""
    mid = np.c_[(p + q) / 2, np.ones(len(p))]
    to_vp = np.cross(mid, vp)[:, :2]                             # normal of the midpoint–VP line
    d = q - p
    cos = np.abs(np.sum(d * to_vp, axis=1)) / np.linalg.norm(d, axis=1) / np.linalg.norm(to_vp, axis=1)
    return np.degrees(np.arcsin(np.clip(cos, 0, 1)))            # d ⟂ normal ⇔ the segment points at the VP


def test_camera_up_is_the_official_ground_truth():
    for pitch, roll, yaw in [(0, 0, 0), (20.0, -7.5, 33.0), (-31.0, 12.0, 250.0)]:
        cam = synth.SynthCamera(640, 480, pitch, roll, 70.0, yaw, (0.5, -1.6, 0.0))
        p, r = math.radians(pitch), math.radians(roll)
        np.testing.assert_allclose(cam.up, [-math.sin(r) * math.cos(p), -math.cos(r) * math.cos(p), math.sin(p)],
                                   atol=1e-15)
        np.testing.assert_allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-15)
        assert np.linalg.det(cam.R) == pytest.approx(1.0)
        assert cam.focal_px == pytest.approx(320 / math.tan(math.radians(35)))
        assert M.decompose_up_vector(cam.up)[0] == pytest.approx(p)


def test_csv_holds_the_exact_camera(dataset):
    root, _ = dataset
    items, split = read_dataset("synthetic", root)
    meta = json.loads((root / synth.META_NAME).read_text())
    assert split == root / synth.CSV_NAME and len(items) == 3 and meta["size"] == [400, 300]
    for item, extra in zip(items, meta["images"]):
        cam = synth.sample(SEED, extra["sample_index"], 400, 300).camera
        gt = item.gt
        assert (gt.pitch, gt.roll, gt.focal_px) == (cam.pitch, cam.roll, cam.focal_px)     # bit-exact round trip
        hv = cam.horizontal_vps
        np.testing.assert_array_equal(gt.hvps, hv[:, :2] / hv[:, 2:])
        assert cv2.imread(str(item.image)).shape == (300, 400, 3)
        np.testing.assert_allclose(gt.camera(400, 300)[0], cam.up, atol=1e-15)


def test_projected_edges_meet_at_the_csv_vanishing_points(dataset):
    """Every 3-D edge of the scene projects onto a line through the VP of its direction, from the CSV."""
    root, _ = dataset
    items, _ = read_dataset("synthetic", root)
    meta = json.loads((root / synth.META_NAME).read_text())
    for item, extra in zip(items, meta["images"]):
        s = synth.sample(SEED, extra["sample_index"], 400, 300)
        edges, axis = s.scene.edges()
        front = np.all(s.camera.to_camera(edges)[..., 2] > 1.0, axis=1)
        pix = s.camera.project(edges[front])
        vps = _csv_vps(item.gt, 400, 300)
        assert set(np.unique(axis[front])) == {0, 1, 2}
        for k in range(3):
            sel = axis[front] == k
            err = _angle_to_vp(pix[sel, 0], pix[sel, 1], vps[k])
            assert err.max() < 1e-7, (k, err.max())


def test_horizon_passes_through_the_horizontal_vps(dataset):
    root, _ = dataset
    items, _ = read_dataset("synthetic", root)
    w, h = 400, 300
    s = min(w, h) / 2
    for item in items:
        up, f_n, _ = item.gt.camera(w, h)
        hl = M.gt_horizon(up, f_n)                                  # normalised, official construction
        hvps_n = np.c_[(item.gt.hvps - [w / 2, h / 2]) / s, np.ones(2)]
        assert np.abs(hvps_n @ hl).max() / np.hypot(*hl[:2]) < 1e-12
        # The ground plane's points at infinity also lie on it.
        far = np.array([[x, 0.0, z] for x in (-1e9, 3e8) for z in (-1e9, 2e9)])
        cam = synth.SynthCamera(w, h, item.gt.pitch, item.gt.roll,
                                math.degrees(2 * math.atan(w / 2 / item.gt.focal_px)), 17.0, (0, -1.5, 0))
        dirs = far @ cam.R.T
        dirs = dirs[dirs[:, 2] > 0]
        pts = (dirs[:, :2] / dirs[:, 2:] * item.gt.focal_px) / s
        assert np.abs(np.c_[pts, np.ones(len(pts))] @ hl).max() / np.hypot(*hl[:2]) < 1e-6


def test_rendered_edges_point_at_the_vanishing_points():
    """LSD on noise-free renders: long segments run towards one of the three VPs of the CSV row."""
    angles = []
    for index in range(4):
        s = synth.sample(SEED, index, 640, 640, noise=False)
        segs = detect_segments(s.image).astype(np.float64)
        segs = segs[np.hypot(segs[:, 2] - segs[:, 0], segs[:, 3] - segs[:, 1]) > 80]
        row = [float(v) for v in synth.csv_row(s.camera, "", "")[2:]]       # what the CSV says
        gt = GroundTruth(pitch=row[1], roll=row[2], focal_px=row[3], hvps=np.array(row[4:]).reshape(2, 2))
        vps = _csv_vps(gt, 640, 640)
        angles.append(np.min([_angle_to_vp(segs[:, :2], segs[:, 2:], v) for v in vps], axis=0))
    a = np.concatenate(angles)
    # Thin stripes far away (LSD fits their centre line, mixing two directions) are the only misses.
    assert len(a) > 40 and (a < 1.0).mean() > 0.9 and np.median(a) < 0.25, (len(a), (a < 1).mean(), np.median(a))


def test_rasterise_covers_exact_areas():
    """Anti-aliased coverage equals the polygon's area to within the 1/4 px supersampling grid."""
    for x0, x1 in [(10.0, 100.0), (10.25, 100.25), (10.5, 100.6), (10.9, 100.75)]:
        poly = np.array([[x0, 5.0], [x1, 5.0], [x1, 30.25], [x0, 30.25]])
        cov = synth.rasterise([poly], np.array([[255, 255, 255]]), 120, 40)[..., 3] / 255.0
        assert cov[15].sum() == pytest.approx(x1 - x0, abs=0.5 / synth.SUPERSAMPLE + 0.01)
        assert cov[:, 50].sum() == pytest.approx(25.25, abs=0.5 / synth.SUPERSAMPLE + 0.01)
    rng = np.random.default_rng(0)
    offsets = []
    for _ in range(100):
        ang = np.sort(rng.uniform(0, 2 * np.pi, 4))
        poly = rng.uniform(20, 40, 2) + rng.uniform(3, 15) * np.stack([np.cos(ang), np.sin(ang)], 1)
        area = synth._area(poly[None])[0]
        perimeter = np.linalg.norm(np.roll(poly, -1, 0) - poly, axis=1).sum()
        cov = synth.rasterise([poly], np.array([[255, 255, 255]]), 60, 60)[..., 3] / 255.0
        offsets.append((cov.sum() - area) / perimeter)            # mean outward shift of the edges, px
    assert abs(np.mean(offsets)) < 0.02 and np.abs(offsets).max() < 0.1


def test_clip_near_cuts_at_the_plane():
    quad = np.array([[[0.0, 0, -1], [2, 0, 1], [2, 1, 1], [0, 1, -1]],       # half behind
                     [[0, 0, 2], [1, 0, 2], [1, 1, 2], [0, 1, 2]],           # in front
                     [[0, 0, -2], [1, 0, -2], [1, 1, -2], [0, 1, -2]]])      # behind
    keep, polys = synth.clip_near(quad, near=0.0)
    np.testing.assert_array_equal(keep, [0, 1])
    np.testing.assert_allclose(polys[0], [[1, 0, 0], [2, 0, 1], [2, 1, 1], [1, 1, 0]])
    np.testing.assert_array_equal(polys[1], quad[1])
    keep, polys = synth.clip_near(np.array([[[0.0, 0, 1], [1, 0, -1], [0, 1, -1]]]), near=0.0)   # one corner
    np.testing.assert_allclose(polys[0], [[0, 0, 1], [0.5, 0, 0], [0, 0.5, 0]])


def test_dataset_files(dataset):
    root, stats = dataset
    items, _ = read_dataset("synthetic", root)
    rows = (root / synth.CSV_NAME).read_text().splitlines()
    assert len(rows) == 3 and all(len(r.split(",")) == 10 for r in rows)
    assert stats["n"] == 3 and stats["images_per_s"] > 0
    for item, row in zip(items, rows):
        segs = read_segments(item.lines)
        assert len(segs) >= synth.MIN_SEGMENTS
        # The line file is LSD on the JPEG as written, 6 decimals.
        want = detect_segments(cv2.imread(str(item.image))).astype(np.float64)
        np.testing.assert_allclose(segs, want, atol=5e-7)
        hfov = float(row.split(",")[2])                       # column 2: FoV across the width
        assert item.gt.focal_px == pytest.approx(200 / math.tan(math.radians(hfov) / 2), rel=1e-12)


def test_samples_are_deterministic():
    a = synth.sample(5, 2, 160, 120).image
    b = synth.sample(5, 2, 160, 120).image
    c = synth.sample(6, 2, 160, 120).image
    np.testing.assert_array_equal(a, b)
    assert np.abs(a.astype(int) - c.astype(int)).mean() > 5


# --------------------------------------------------------------------------- rooms and corridors

def test_room_edges_meet_the_vanishing_points_and_the_room_is_closed():
    """Rooms seen from inside: every 3-D edge projects through the VP of its direction (from the CSV row),
    the camera keeps ROOM_MARGIN from every surface, and no pixel shows the sky/ground background."""
    corridors = 0
    for index in range(6):
        s = synth.sample(SEED, index, 400, 300, noise=False, scene="room")
        eye = np.asarray(s.camera.position)
        gap = np.abs(np.einsum("nk,nk->n", s.scene.normals, eye[None] - s.scene.quads[:, 0]))
        assert gap.min() >= synth.ROOM_MARGIN - 1e-9
        assert -s.camera.position[1] >= synth.SynthRanges().room_camera_height[0]
        row = [float(v) for v in synth.csv_row(s.camera, "", "")[2:]]
        gt = GroundTruth(pitch=row[1], roll=row[2], focal_px=row[3], hvps=np.array(row[4:]).reshape(2, 2))
        vps = _csv_vps(gt, 400, 300)
        edges, axis = s.scene.edges()
        front = np.all(s.camera.to_camera(edges)[..., 2] > 0.5, axis=1)
        pix = s.camera.project(edges[front])
        for k in range(3):
            sel = axis[front] == k
            if sel.any():
                assert _angle_to_vp(pix[sel, 0], pix[sel, 1], vps[k]).max() < 1e-7
        polys, colors = synth.project_scene(s.camera, s.scene)
        cover = synth.rasterise(polys, colors, 400, 300)[..., 3]
        # Closed: the seams between faces leave slivers of a few of a pixel's 4×4 sub-pixels open (the erosion
        # that keeps each face's own area exact), never a pixel more background than room, nor a hole.
        assert cover.min() > 128 and cover.mean() > 254.9, (cover.min(), cover.mean())
        corridors += synth.random_room(np.random.default_rng([SEED, index]))[1]   # the draw sample() made first
    assert 0 < corridors < 6                           # both kinds drawn


def test_room_dataset_records_its_scene(tmp_path):
    stats = synth.write_dataset(tmp_path, 2, seed=SEED, width=320, height=240, scene="room")
    meta = json.loads((tmp_path / synth.META_NAME).read_text())
    items, _ = read_dataset("synthetic", tmp_path)
    assert stats["n"] == 2 and meta["scene"] == "room" and len(items) == 2
    for item, extra in zip(items, meta["images"]):
        cam = synth.sample(SEED, extra["sample_index"], 320, 240, scene=meta["scene"]).camera
        assert (item.gt.pitch, item.gt.roll, item.gt.focal_px) == (cam.pitch, cam.roll, cam.focal_px)
        assert len(read_segments(item.lines)) >= synth.MIN_SEGMENTS
    # A street set from the same seed is another set: the scene is part of the recipe.
    assert synth.sample(SEED, 0, 320, 240).camera != synth.sample(SEED, 0, 320, 240, scene="room").camera


def test_unknown_scene_is_refused(tmp_path):
    from runtime.errors import InvalidOptionError

    with pytest.raises(InvalidOptionError, match="scene 'forest' is not one of street, room"):
        synth.sample(0, 0, 64, 48, scene="forest")
    with pytest.raises(InvalidOptionError, match="scene 'forest'"):
        synth.write_dataset(tmp_path / "set", 1, scene="forest")
    assert not (tmp_path / "set").exists()                 # refused before anything is written



@pytest.mark.parametrize("kwargs, why", [
    ({"n": -1}, r"n must be an integer >= 0, got -1"),                       # was UnboundLocalError
    ({"n": 2.0}, r"n must be an integer >= 0, got 2\.0"),
    ({"seed": -3}, r"seed must be an integer >= 0, got -3"),
    ({"width": 0}, r"width must be an integer from 16 to 8192 px, got 0"),   # was ZeroDivisionError
    ({"height": 0}, r"height must be an integer from 16 to 8192 px, got 0"),  # was OpenCV's "Bad argument"
    ({"width": 320.5}, r"width must be an integer"),
    ({"height": 9000}, r"height must be an integer from 16 to 8192 px, got 9000"),
    ({"ranges": (45, 100)}, r"ranges must be a SynthRanges, got tuple"),
])
def test_write_dataset_refuses_bad_arguments_before_touching_the_folder(kwargs, why, tmp_path):
    from runtime.errors import InvalidOptionError

    root = tmp_path / "set"
    root.mkdir()
    (root / synth.CSV_NAME).write_text("an earlier run's ground truth\n")
    with pytest.raises(InvalidOptionError, match=why):
        synth.write_dataset(root, **{"n": 1, **kwargs})
    assert (root / synth.CSV_NAME).read_text() == "an earlier run's ground truth\n"
    assert sorted(p.name for p in root.iterdir()) == [synth.CSV_NAME]
    with pytest.raises(InvalidOptionError, match="width must be an integer from 16"):
        synth.sample(0, 0, 8, 48)

def test_tall_wide_room_views_are_closed():
    """A surface 0.6 m away seen far off the axis (a 1:3 portrait frame at 100° across): still drawn."""
    ranges = synth.SynthRanges(hfov=(100.0, 100.0))
    for index in range(8):
        s = synth.sample(3, index, 160, 480, ranges, noise=False, scene="room")
        polys, colors = synth.project_scene(s.camera, s.scene)
        cover = synth.rasterise(polys, colors, 160, 480)[..., 3]
        assert cover.min() > 128 and cover.mean() > 254.5, (index, cover.min(), cover.mean())


def test_synth_draws_the_camera_from_the_ranges_given_and_refuses_others(tmp_path, capsys):
    from runtime.cli.main import main
    from runtime.errors import InvalidOptionError

    # A York-Urban-like camera: one FoV, a level-ish pitch, no roll (negative ranges need no "=").
    out = tmp_path / "yud"
    assert main(["synth", "--out", str(out), "--n", "4", "--size", "320x240", "--hfov", "50.7", "--pitch", "-5,5",
                 "--roll", "0", "--no-progress"]) == 0
    items, _ = read_dataset("synthetic", out)
    assert len(items) == 4
    for item in items:
        assert item.gt.focal_px == pytest.approx(160 / math.tan(math.radians(50.7) / 2), rel=1e-12)
        assert -5 <= item.gt.pitch <= 5 and item.gt.roll == 0.0
    assert len({item.gt.pitch for item in items}) == 4
    meta = json.loads((out / synth.META_NAME).read_text())
    assert meta["ranges"]["hfov"] == [50.7, 50.7] and meta["ranges"]["pitch"] == [-5.0, 5.0]
    assert meta["ranges"]["yaw"] == [0.0, 360.0]                    # the others keep their defaults
    extra = meta["images"][0]                                       # and the recipe rebuilds each image
    cam = synth.sample(meta["seed"], extra["sample_index"], 320, 240, synth.SynthRanges(
        **{k: tuple(v) for k, v in meta["ranges"].items()})).camera
    assert (cam.pitch, cam.roll, cam.hfov) == (items[0].gt.pitch, 0.0, 50.7)
    # Ranges outside what the renders were built for, reversed, or not numbers: refused, nothing written.
    capsys.readouterr()
    for flags, message in ((["--pitch", "10,-5"], "--pitch must lie within [-45, 45], low <= high; got 10 to -5"),
                           (["--hfov", "120"], "--hfov must lie within [10, 100], low <= high; got 120"),
                           (["--roll", "-50,0"], "--roll must lie within [-45, 45], low <= high; got -50 to 0"),
                           (["--pitch", "-inf,0"], "--pitch must lie within [-45, 45], low <= high; got -inf to 0"),
                           (["--pitch", "-NaN"], "--pitch must lie within [-45, 45], low <= high; got nan")):
        assert main(["synth", "--out", str(tmp_path / "bad"), "--n", "1", *flags]) == 2
        assert message in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["synth", "--out", str(tmp_path / "bad"), "--n", "1", "--hfov", "wide"])
    assert "'wide' is not A,B" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    with pytest.raises(InvalidOptionError, match=r"SynthRanges.hfov must be two numbers"):
        synth.SynthRanges(hfov=50.0)
    with pytest.raises(InvalidOptionError, match=r"SynthRanges.pitch must lie within \[-45, 45\]"):
        synth.SynthRanges(pitch=(float("nan"), 1.0))
    with pytest.raises(InvalidOptionError, match=r"SynthRanges.pitch must be two numbers .* got '19'"):
        synth.SynthRanges(pitch="19")


def test_a_rerun_into_a_folder_leaves_only_its_own_files_and_truth(tmp_path, capsys):
    from runtime.cli.main import main

    out = tmp_path / "set"
    synth.write_dataset(out, 3, seed=5, width=64, height=48)
    # Interrupted after its first image: the earlier run's ground truth is gone, not left describing
    # the new images (eval would have scored seed 7's renders against seed 5's cameras).
    def stop(name):
        raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        synth.write_dataset(out, 3, seed=7, width=64, height=48, progress=stop)
    assert not (out / synth.CSV_NAME).exists() and not (out / synth.META_NAME).exists()
    # A complete run of fewer images: the earlier run's extra images and line files are removed, and a
    # file that is not one of ours stays.
    (out / "images" / "mine.jpg").write_bytes(b"the user's")
    stats = synth.write_dataset(out, 1, seed=7, width=64, height=48)
    assert sorted(p.name for p in (out / "images").iterdir()) == ["mine.jpg", "synth_000000.jpg"]
    assert [p.name for p in (out / "lines").iterdir()] == ["synth_000000_line.csv"]
    assert len(read_dataset("synthetic", out)[0]) == 1
    # At 16x16 nearly every view is bare: the images are kept, and their count is said.
    assert stats["few_segments"] == json.loads((out / synth.META_NAME).read_text())["few_segments"]
    assert main(["synth", "--out", str(tmp_path / "tiny"), "--n", "2", "--size", "16x16", "--no-progress"]) == 0
    assert "2 of them have fewer than 12 segments after 20 cameras" in capsys.readouterr().err
    assert json.loads((tmp_path / "tiny" / synth.META_NAME).read_text())["few_segments"] == 2
    # A seed numpy refuses and a size beyond what a render can hold are refused before anything is written.
    for flags, cause in ((["--seed", "-1"], "argument --seed: must be >= 0"),
                         (["--size", "9000x16"], "is too large: both sides must be <= 8192 px")):
        with pytest.raises(SystemExit):
            main(["synth", "--out", str(tmp_path / "bad"), "--n", "1", *flags])
        assert cause in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_entries_found_in_the_output_folder_are_replaced_never_written_through(tmp_path):
    # A symlink at an image's or line file's name was followed (a file outside --out overwritten), a FIFO
    # there (or at the CSV's temporary name) blocked the run, and a folder at a stale name lost it at cleanup.
    import os

    out = tmp_path / "set"
    (out / "images").mkdir(parents=True)
    (out / "lines").mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("not yours")
    (out / "lines" / "synth_000001_line.csv").symlink_to(victim)
    os.mkfifo(out / "images" / "synth_000000.jpg")
    os.mkfifo(out / f".{synth.CSV_NAME}.tmp")
    (out / "lines" / "synth_000005_line.csv").mkdir()              # beyond this run's n: left alone
    synth.write_dataset(out, 2, seed=5, width=64, height=48)
    assert victim.read_text() == "not yours"
    for path in (out / "images" / "synth_000000.jpg", out / "lines" / "synth_000001_line.csv"):
        assert path.is_file() and not path.is_symlink()
    assert cv2.imread(str(out / "images" / "synth_000000.jpg")).shape == (48, 64, 3)
    umask = os.umask(0)
    os.umask(umask)
    for path in (out / "images" / "synth_000000.jpg", out / synth.CSV_NAME):     # modes as open() gives them
        assert path.stat().st_mode & 0o777 == 0o666 & ~umask
    assert (out / "lines" / "synth_000005_line.csv").is_dir()
    assert len(read_dataset("synthetic", out)[0]) == 2
    assert not [p for p in out.rglob("*.tmp") if not p.name.startswith(f".{synth.CSV_NAME}.tmp")]
    # A folder at a name this run writes is named in the error.
    (out / "lines" / "synth_000000_line.csv").unlink()
    (out / "lines" / "synth_000000_line.csv").mkdir()
    with pytest.raises(IsADirectoryError, match="a folder is in the way of the file: .*synth_000000_line.csv"):
        synth.write_dataset(out, 1, seed=5, width=64, height=48)


def test_synth_refuses_an_empty_out_and_views_the_renders_do_not_cover(tmp_path, capsys, monkeypatch):
    from runtime.cli.main import main

    monkeypatch.chdir(tmp_path)
    assert main(["synth", "--out", "", "--n", "1", "--no-progress"]) == 2
    assert "the output folder's name is empty" in capsys.readouterr().err and not list(tmp_path.iterdir())
    # A 16x2048 room at 100° is a vertical FoV of 179.2°: half of each image was left uncovered.
    assert main(["synth", "--out", "tall", "--n", "1", "--scene", "room", "--hfov", "100", "--size", "16x2048",
                 "--no-progress"]) == 2
    assert "is a vertical FoV of 179.2°, more than the renders cover (170°)" in capsys.readouterr().err
    assert not (tmp_path / "tall").exists()


def test_synth_out_of_memory_names_the_size(tmp_path):
    # An 8192x8192 render needs ~4 GB: with less, a traceback (numpy's _ArrayMemoryError) lost the message.
    import os
    import subprocess
    import sys

    from tests.support import REPO

    script = ("import resource, sys\n"
              "cap = 2500 << 20\n"
              "resource.setrlimit(resource.RLIMIT_AS, (cap, cap))\n"
              "from runtime.cli.main import main\n"
              "sys.exit(main(sys.argv[1:]))\n")
    res = subprocess.run([sys.executable, "-c", script, "synth", "--out", str(tmp_path / "big"), "--n", "1",
                          "--size", "8192x8192", "--no-progress"], capture_output=True, text=True, cwd=REPO,
                         timeout=300, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr[-3000:]
    assert "out of memory rendering 8192x8192 images" in res.stderr
