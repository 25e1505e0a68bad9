"""Readers of the official evaluation layouts (reference/sofi.md §8) → ``Item`` lists.

* ``gsv``: the SOFI/CTRL-C CSV (no header): ``0`` image path, ``1`` line-file path
  (both relative to ``--root``, the folder ``google_street_view_191210/manhattan/``),
  ``2`` FoV, ``3`` pitch, ``4`` roll (degrees), ``5`` focal (px), ``6,7`` and ``8,9`` the
  horizontal VPs (px). Default CSV: ``gsv_test_20210313.csv`` in the root or its
  ``data_csv/``; else pass ``--split`` (the SOFI repository's ``data_csv/``).
* ``hlw``: ``hlw_test.csv``: ``0`` image path relative to the root (``hlw/images/``),
  ``1..4`` horizon endpoints x1, y1, x2, y2 in centred pixels with y up; line file
  ``<image>_line.csv`` next to the image.
* ``holicity``: one id per row (``holicity-test-split.csv``, or ``split/test-split.csv``
  under the root ``holicity/``); ``image/<id>_imag.jpg``, ``geo/<id>_camr.npz`` (``pitch``
  and the vertical ``fov`` in degrees; roll 0), ``line/<id>_line.csv``. When
  ``split/filelist.txt`` exists its order is used, as by the official loader.
* ``synthetic``: the ``gsv`` layout written by ``sofi-edge synth`` (``synthetic.csv``).
* ``ecd``: Eurasian Cities (``gt.csv`` with a header: ``file`` relative to the root, ``hor_a, hor_b,
  hor_c`` the horizon ``a·x + b·y + c = 0`` in pixels, y down; optional ``lezama_split``
  (train/test) kept as the image's subset). Horizon only: the camera is unknown.
* ``yud``: York Urban DB as distributed: ``cameraParameters.mat`` (``focal`` and ``pixelSize`` in
  mm, ``pp`` 1-based px), one folder ``P…/`` per image with ``P….jpg`` and
  ``P…GroundTruthVP_CamParams.mat`` (``vp``: columns are unit directions, x right, **y up**, z
  forward, column 2 vertical); ``Manhattan_Image_DB_Names.mat`` fixes the order and
  ``ECCV_TrainingAndTestImageNumbers.mat`` the subsets when present. The horizon follows Lezama
  et al.: the line through columns 1 and 3 projected with f = 1.08·W and the dataset's pp; the
  camera (up = column 2, focal = focal/pixelSize) gives the up-direction and FoV errors. Needs
  scipy (the ``eval`` extra).

Values are kept in float64 (the official loaders cast the CSV to float32, a ~1e-6°
difference).
"""
from __future__ import annotations

import csv
import io
import math
import os
import warnings
import zipfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from runtime.evaluation import matfile
from runtime.evaluation import metrics as M
from runtime.geometry import focal_from_fov
from runtime.errors import DatasetError

DATASETS: tuple[str, ...] = ("gsv", "hlw", "holicity", "synthetic", "ecd", "yud")
DEFAULT_SPLITS: dict[str, tuple[str, ...]] = {
    "gsv": ("gsv_test_20210313.csv", "data_csv/gsv_test_20210313.csv", "../data_csv/gsv_test_20210313.csv"),
    "hlw": ("hlw_test.csv", "data_csv/hlw_test.csv", "../hlw_test.csv", "../../data_csv/hlw_test.csv"),
    "holicity": ("split/test-split.csv", "holicity-test-split.csv", "data_csv/holicity-test-split.csv",
                 "../../data_csv/holicity-test-split.csv"),
    "synthetic": ("synthetic.csv",),
    "ecd": ("gt.csv",),
    "yud": ("cameraParameters.mat",),
}
SPLIT_SOURCE = {"gsv": "gsv_test_20210313.csv", "hlw": "hlw_test.csv", "holicity": "holicity-test-split.csv"}
YUD_NAMES = "Manhattan_Image_DB_Names"   # the variable of Manhattan_Image_DB_Names.mat
YUD_LEZAMA_FOCAL = 1.08              # Lezama et al.'s YUD horizon: the horizontal VPs projected with f = 1.08·W


@dataclass(frozen=True)
class GroundTruth:
    """One image's annotation, as the dataset gives it (angles in degrees, GSV CSV convention)."""

    pitch: float | None = None
    roll: float | None = None
    focal_px: float | None = None                       # GSV / synthetic
    fov: float | None = None                            # Holicity: vertical FoV, degrees
    horizon_hlw: tuple[float, float, float, float] | None = None   # HLW: x1, y1, x2, y2 centred px, y up
    hvps: np.ndarray | None = None                      # [2, 2] px (GSV / synthetic)
    horizon_px: tuple[float, float, float] | None = None  # ECD / YUD: a·x + b·y + c = 0, px, y down
    up: tuple[float, float, float] | None = None        # YUD: camera-frame up (x right, y down, z forward)
    yud_vp: np.ndarray | None = None                    # YUD: [3, 3] the annotated directions (columns, y up)
    principal_point: tuple[float, float] | None = None  # YUD: 0-based px

    @property
    def has_camera(self) -> bool:
        return self.pitch is not None or (self.up is not None and self.focal_px is not None)

    def camera(self, width: int, height: int) -> tuple[np.ndarray, float, float]:
        """Official ``(up [3], f_n, fovy rad)`` for a ``width × height`` image."""
        if not self.has_camera:
            raise DatasetError("this annotation has only a horizon (HLW); it has no camera to compare with.")
        if self.up is not None:
            return (np.asarray(self.up, np.float64), M.normalised_focal(self.focal_px, width, height),
                    M.gt_fovy(self.focal_px, height))
        up = M.gt_up_vector(self.pitch, self.roll)
        if self.fov is not None:
            fovy = np.radians(self.fov)
            return up, focal_from_fov(float(fovy), 2), float(fovy)
        return up, M.normalised_focal(self.focal_px, width, height), M.gt_fovy(self.focal_px, height)

    def horizon_y(self, width: int, height: int) -> np.ndarray:
        """``[2]`` y of the GT horizon at the left and right borders (centred px, y down)."""
        if self.horizon_hlw is not None:
            return M.horizon_y_hlw(*self.horizon_hlw, width)
        if self.horizon_px is not None:
            return M.horizon_y_pixels(np.array(self.horizon_px), width, height)
        if self.yud_vp is not None:
            line = lezama_yud_horizon(self.yud_vp, self.principal_point, width)
            return M.horizon_y_pixels(np.array(line), width, height)
        up, f_n, _ = self.camera(width, height)
        return M.horizon_y_normalised(M.gt_horizon(up, f_n), width, height)


@dataclass(frozen=True)
class Item:
    """One evaluation image: its official name (CSV ``filename``), files and annotation."""

    name: str
    image: Path
    lines: Path | None
    gt: GroundTruth
    subset: str = ""                                    # e.g. ECD's Lezama split (train/test), YUD's ECCV one
    problem: str = ""                                   # why its own annotation file could not be read: the
                                                        # image is then a failure of the run, not evaluated


# Bounds on an annotation's numbers: beyond them a file is not an image's annotation, and the errors would
# overflow (a focal of 1e308 px made f_n = inf and the errors NaN).
MAX_FOCAL_PX = 1e7                  # a 0.0001° field of view across a 2000 px side
MIN_FOCAL_PX = 1e-3
MAX_COORDINATE_PX = 1e7             # a point (horizon, principal point) this far from the image

MAX_SPLIT_BYTES = 1 << 24           # 16 MiB: the largest official split (GSV, HLW) is under 1 MB; csv takes ~10× in memory


def _rows(path: Path) -> list[list[str]]:
    with _reading_csv(path), _open_text(path) as fh:
        return [row for row in csv.reader(fh) if row and any(cell.strip() for cell in row)]


def _open_text(path: Path, newline: str | None = "") -> io.TextIOWrapper:
    """``path`` opened as UTF-8 text (a byte-order mark allowed), at most ``MAX_SPLIT_BYTES``; ``newline``
    as ``open``'s ("" for csv, None for plain lines)."""
    size = path.stat().st_size
    if size > MAX_SPLIT_BYTES:
        raise DatasetError(f"{path} is {size} bytes, more than a split file's {MAX_SPLIT_BYTES}; is it the "
                           "dataset's own file?")
    return open(path, newline=newline, encoding="utf-8-sig")


@contextmanager
def _reading_csv(path: Path) -> Iterator[None]:
    """A split file that is no UTF-8 text or no CSV (a field over csv's limit…) is a DatasetError naming it."""
    try:
        yield
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{path} is not UTF-8 text (byte {exc.start}: {exc.reason}); is it the dataset's "
                           "own file?") from None
    except csv.Error as exc:
        raise DatasetError(f"{path} is not a readable CSV ({exc}); is it the split file?") from None


def _outside(root: Path, rel: str, where: str) -> str:
    """Why the file ``rel`` named at ``where`` is not taken ("" when it lies under ``root``): a split
    file's paths are relative to the dataset's folder, so an absolute one or one that climbs out of it
    (``../``) is that image's failure. Checked on the path's text: a root may hold symlinked folders."""
    norm = os.path.normpath(rel)
    if os.path.isabs(rel) or norm == ".." or norm.startswith(".." + os.sep) or "\0" in rel:
        return f"{where}: {rel!r} is not a file under --root {root}; the split's paths are relative to it."
    return ""


def find_split(dataset: str, root: Path, split: str | Path | None) -> Path:
    """The split/annotation file: ``split`` if given, else the first default that exists."""
    if split is not None:
        path = Path(split)
        if not path.is_file():
            raise DatasetError(f"split file {path} not found; check --split.")
        return path
    for rel in DEFAULT_SPLITS[dataset]:
        if (root / rel).is_file():
            return root / rel
    tried = ", ".join(str(root / rel) for rel in DEFAULT_SPLITS[dataset])
    if dataset == "synthetic":
        fix = "write the set with `sofi-edge synth --out DIR`"
    elif dataset in SPLIT_SOURCE:
        fix = f"pass --split path/to/{SPLIT_SOURCE[dataset]} (in the SOFI repository's data_csv/)"
    else:
        fix = f"--root must be the {dataset.upper()} folder as its authors distribute it (docs/evaluation.md)"
    raise DatasetError(f"no {dataset} split file found (tried {tried}); {fix}.")


def number(text: str) -> float:
    """A split file's number, as the official readers (pandas, numpy) read it: Python's ``float`` alone also
    takes ``1_0`` as 10, which no CSV means."""
    if "_" in text:
        raise ValueError(f"{text!r} is not a number")
    return float(text)


def _float(row: list[str], i: int, path: Path, line: int) -> float:
    try:
        value = number(row[i])
    except (IndexError, ValueError):
        raise DatasetError(f"{path}:{line}: column {i} is not a number ({row!r}); is this a {path.stem} file "
                           "in the official layout (reference/sofi.md §8)?") from None
    if not math.isfinite(value):
        raise DatasetError(f"{path}:{line}: column {i} is {row[i]!r}, not a finite number.")
    return value


def read_gsv(root: Path, split: Path) -> list[Item]:
    """The GSV (and synthetic) CSV: image, line file, FoV, pitch, roll, focal, hvp1 x y, hvp2 x y."""
    items = []
    for n, row in enumerate(_rows(split), 1):
        v = [_float(row, i, split, n) for i in range(2, 10)]
        if not (0 < v[0] < 180 and 0 < v[3] <= MAX_FOCAL_PX):
            raise DatasetError(f"{split}:{n}: FoV {v[0]:g}° and focal {v[3]:g} px must be positive (FoV below 180°, "
                               f"the focal at most {MAX_FOCAL_PX:g} px).")
        gt = GroundTruth(pitch=v[1], roll=v[2], focal_px=v[3], hvps=np.array(v[4:8]).reshape(2, 2))
        problem = _outside(root, row[0], f"{split}:{n}") or _outside(root, row[1], f"{split}:{n}")
        items.append(Item(row[0], root / row[0], root / row[1], GroundTruth() if problem else gt, problem=problem))
    return items


def read_hlw(root: Path, split: Path) -> list[Item]:
    """``hlw_test.csv``: image, x1, y1, x2, y2 (centred px, y up); lines in ``<image>_line.csv``."""
    items = []
    for n, row in enumerate(_rows(split), 1):
        hl = tuple(_float(row, i, split, n) for i in range(1, 5))
        problem = _outside(root, row[0], f"{split}:{n}")
        if hl[:2] == hl[2:]:
            problem = problem or f"{split}:{n}: the horizon's two points coincide ({hl[0]:g}, {hl[1]:g}); no line."
        if max(abs(v) for v in hl) > MAX_COORDINATE_PX:
            problem = problem or (f"{split}:{n}: the horizon's points {hl} lie beyond {MAX_COORDINATE_PX:g} px of "
                                  "the centre; they are not an image's.")
        # The official layout: images/x.jpg's segments are images/x_line.csv (the name's suffix replaced).
        suffix = Path(row[0]).suffix
        line_file = root / ((row[0][: -len(suffix)] if suffix else row[0]) + "_line.csv")
        items.append(Item(row[0], root / row[0], line_file,
                          GroundTruth() if problem else GroundTruth(horizon_hlw=hl), problem=problem))
    return items


def read_holicity(root: Path, split: Path) -> list[Item]:
    """Holicity ids → image, ``geo`` npz (pitch, vertical fov; roll 0), line file."""
    wanted = [row[0].strip() for row in _rows(split)]
    if "" in wanted:
        raise DatasetError(f"{split}:{wanted.index('') + 1}: an empty id; each row names one Holicity image.")
    filelist = root / "split" / "filelist.txt"
    ids, missing = wanted, []
    if filelist.is_file() and wanted:
        # Holicity's own filelist.txt gives the order; an id of the split that it lacks is not dropped
        # (the score would rise with it gone) but fails, named; one it repeats is scored once.
        keep, width = set(wanted), len(wanted[0])
        with _reading_csv(filelist), _open_text(filelist, newline=None) as fh:
            ids = list(dict.fromkeys(i for i in fh.read().split("\n") if i and i[:width] in keep))
        listed = {i[:width] for i in ids}
        missing = [i for i in wanted if i not in listed]
    items = []
    for n, ident in enumerate(ids, 1):
        geo = root / "geo" / f"{ident}_camr.npz"
        image, lines = root / "image" / f"{ident}_imag.jpg", root / "line" / f"{ident}_line.csv"
        try:
            if problem := _outside(root / "image", ident, str(filelist) if ids is not wanted else f"{split}:{n}"):
                raise DatasetError(problem)
            if not geo.is_file():
                raise DatasetError(f"{geo} not found; --root must be the Holicity folder holding image/, geo/, "
                                   "line/.")
            pitch, fov = _holicity_camera(geo)
        except DatasetError as exc:                     # this image's camera file only: the others go on
            items.append(Item(ident, image, lines, GroundTruth(), problem=str(exc)))
            continue
        items.append(Item(ident, image, lines, GroundTruth(pitch=pitch, roll=0.0, fov=fov)))
    items += [Item(i, root / "image" / f"{i}_imag.jpg", root / "line" / f"{i}_line.csv", GroundTruth(),
                   problem=f"{filelist} does not list {i!r}, which {split} does") for i in missing]
    return items


HOLICITY_MEMBER_BYTES = 1 << 16      # a camera file's .npy members hold one number each
HOLICITY_FILE_BYTES = 1 << 20        # ... and the file a few of them (~1 KB)


def _holicity_camera(geo: Path) -> tuple[float, float]:
    """``pitch`` and ``fov`` of a Holicity ``_camr.npz``: each a finite numeric scalar, read from its .npy
    member after its header (shape, dtype) is checked, members of at most 64 KB inflated (the zip's own
    sizes, which its reader holds them to), no pickles; a pitch within ±90° and a FoV in (0°, 180°)."""
    values = []
    try:
        size = geo.stat().st_size
        if size > HOLICITY_FILE_BYTES:          # zipfile reads every member's entry: 200 000 took 139 MB
            raise DatasetError(f"{geo} is {size} bytes; a Holicity camera file holds a few numbers (at most "
                               f"{HOLICITY_FILE_BYTES}).")
        with zipfile.ZipFile(geo) as archive:
            for key in ("pitch", "fov"):
                info = archive.getinfo(f"{key}.npy")        # KeyError: not there
                if info.file_size > HOLICITY_MEMBER_BYTES:
                    raise DatasetError(f"{geo}: {key}.npy is {info.file_size} bytes inflated; a camera file's "
                                       "member holds one number.")
                member = io.BytesIO(archive.read(info))
                version = np.lib.format.read_magic(member)
                shape, _, dtype = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                                   else np.lib.format.read_array_header_2_0)(member)
                if math.prod(shape) != 1 or dtype.kind not in "iuf":
                    raise DatasetError(f"{geo}: {key} is {dtype} of shape {shape}, not one number.")
                member.seek(0)
                values.append(float(np.lib.format.read_array(member, allow_pickle=False).ravel()[0]))
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError, MemoryError) as exc:
        raise DatasetError(f"{geo} is not a Holicity camera file with pitch and fov ({exc}).") from None
    pitch, fov = values
    if not (math.isfinite(pitch) and abs(pitch) <= 90 and math.isfinite(fov) and 0 < fov < 180):
        raise DatasetError(f"{geo}: pitch {pitch:g}° and fov {fov:g}° are not a camera's (|pitch| ≤ 90°, "
                           "0° < fov < 180°).")
    return pitch, fov


def read_ecd(root: Path, split: Path) -> list[Item]:
    """Eurasian Cities ``gt.csv`` (header): ``file``, ``hor_a, hor_b, hor_c`` (px, y down), ``lezama_split``."""
    with _reading_csv(split), _open_text(split) as fh:
        reader = csv.DictReader(fh)
        wanted = ("file", "hor_a", "hor_b", "hor_c", "lezama_split")
        missing = set(wanted[:4]) - set(reader.fieldnames or ())
        if missing:
            raise DatasetError(f"{split} lacks the column(s) {sorted(missing)}; expected the ECD gt.csv "
                               "(file, hor_a, hor_b, hor_c, ...).")
        twice = sorted({k for k in wanted if (reader.fieldnames or []).count(k) > 1})
        if twice:                                       # DictReader would take the last one's values silently
            raise DatasetError(f"{split} has the column(s) {twice} more than once in its header; which one "
                               "holds the annotation?")
        items = []
        for n, row in enumerate(reader, 2):
            vals = list(row.values())
            try:
                given = line = tuple(number(row[k]) for k in ("hor_a", "hor_b", "hor_c"))
            except (TypeError, ValueError):
                raise DatasetError(f"{split}:{n}: hor_a/hor_b/hor_c are not numbers ({vals!r}).") from None
            norm = math.hypot(line[0], line[1])
            unit = tuple(v / norm for v in line) if math.isfinite(norm) and norm > 0 else ()
            if not (unit and all(math.isfinite(v) for v in unit)):
                raise DatasetError(f"{split}:{n}: the horizon {line} is not a line a·x + b·y + c = 0.")
            line = unit                                 # the same line with a unit normal, as the metric takes it
            if not (row.get("file") or "").strip():
                raise DatasetError(f"{split}:{n}: no image in the file column ({vals!r}).")
            problem = _outside(root, row["file"], f"{split}:{n}")
            if abs(line[2]) > MAX_COORDINATE_PX:      # as HLW's: scored, it made the mean error ~1e297
                problem = problem or (f"{split}:{n}: the horizon {given} passes {abs(line[2]):g} px from the "
                                      f"image's corner, beyond {MAX_COORDINATE_PX:g} px; it is not an image's.")
            items.append(Item(row["file"], root / row["file"], None,
                              GroundTruth() if problem else GroundTruth(horizon_px=line),
                              subset=(row.get("lezama_split") or "").strip(), problem=problem))
    return items


def _yud_names(root: Path) -> list[str]:
    """Image folder names in the dataset's order (``Manhattan_Image_DB_Names.mat``), else sorted ``P*/``."""
    names_file = root / "Manhattan_Image_DB_Names.mat"
    if not names_file.is_file():
        return sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("P"))
    names = []
    for k, raw in enumerate(matfile.strings(matfile.load(names_file, (YUD_NAMES,)), YUD_NAMES, names_file)):
        name = raw.strip().strip("\\/")                # the distributed names end in a backslash
        if name in ("", ".", "..") or any(c in name for c in "/\\\0"):
            raise DatasetError(f"{names_file}: entry {k + 1} of {YUD_NAMES!r} is {raw!r}, not the name of "
                               "a folder under the root.")
        names.append(name)
    return names


def _yud_subsets(root: Path, count: int) -> list[str]:
    path = root / "ECCV_TrainingAndTestImageNumbers.mat"
    subsets = [""] * count
    if path.is_file():
        keys = ("trainingSetIndex", "testSetIndex")
        mat = matfile.load(path, keys)
        for key, label in zip(keys, ("train", "test")):
            index = matfile.numbers(mat, key, None, path).ravel() if key in mat else np.zeros(0)
            bad = index[(index != np.round(index)) | (index < 1) | (index > count)]
            if bad.size:
                raise DatasetError(f"{path}: {key!r} holds {bad[0]:g}, not an image number from 1 to {count}.")
            for i in index.astype(int):
                if subsets[i - 1] not in ("", label):     # the last list would win silently
                    raise DatasetError(f"{path}: image {i} is in both {keys[0]!r} and {keys[1]!r}; the ECCV "
                                       "split puts each image in one.")
                subsets[i - 1] = label
    return subsets


def lezama_yud_horizon(vp: np.ndarray, pp: tuple[float, float], width: int) -> tuple[float, float, float]:
    """Lezama et al.'s YUD horizon: columns 1 and 3 of ``vp`` (y up) projected with f = 1.08·W and ``pp``
    (0-based px), the line through them as ``a·x + b·y + c = 0`` in px, y down, (a, b) unit."""
    f = YUD_LEZAMA_FOCAL * width
    K = np.array([[f, 0.0, pp[0]], [0.0, f, pp[1]], [0.0, 0.0, 1.0]])
    flip = np.diag([1.0, -1.0, 1.0])                    # the dataset's y up → image y down
    p1, p3 = (K @ flip @ vp[:, k] for k in (0, 2))
    line = np.cross(p1, p3)
    norm = math.hypot(line[0], line[1])
    if norm < 1e-12:
        raise DatasetError("the two horizontal vanishing directions coincide; no horizon.")
    return tuple(float(v) for v in line / norm)


YUD_VP_SKEW_DEG = 10.0      # the distributed directions are 0.6–0.8° from orthogonal; more is not a Manhattan frame


def _yud_vp(gt_file: Path) -> np.ndarray:
    """The ``vp`` of one York Urban image: three unit columns, each pair within ``YUD_VP_SKEW_DEG`` of
    orthogonal (DatasetError)."""
    vp = matfile.numbers(matfile.load(gt_file, ("vp",)), "vp", (3, 3), gt_file)
    norms = np.linalg.norm(vp, axis=0)
    if not (norms > 1e-6).all():
        raise DatasetError(f"{gt_file}: column {int(np.argmin(norms)) + 1} of 'vp' is zero, not a direction.")
    vp = vp / norms                                     # unit directions, as distributed
    cosines = np.abs(vp.T @ vp)[np.triu_indices(3, 1)]
    if cosines.max() > math.sin(math.radians(YUD_VP_SKEW_DEG)):   # a Manhattan frame's are ~orthogonal
        k = int(np.argmax(cosines))
        a, b = ((1, 2), (1, 3), (2, 3))[k]
        raise DatasetError(f"{gt_file}: columns {a} and {b} of 'vp' are "
                           f"{math.degrees(math.acos(min(1.0, cosines[k]))):.1f}° apart, not the near-orthogonal "
                           "directions of a Manhattan frame.")
    return vp


def read_yud(root: Path, split: Path) -> list[Item]:
    """York Urban DB: ``cameraParameters.mat`` (``split``) and one ``P…/`` folder per image."""
    cam = matfile.load(split, ("focal", "pixelSize", "pp"))
    focal_mm = float(matfile.numbers(cam, "focal", (1,), split)[0])
    pixel_mm = float(matfile.numbers(cam, "pixelSize", (1,), split)[0])
    pp = matfile.numbers(cam, "pp", (2,), split) - 1.0  # MATLAB's 1-based pixel centres → 0-based
    if not (focal_mm > 0 and pixel_mm > 0):
        raise DatasetError(f"{split}: focal {focal_mm} and pixelSize {pixel_mm} must be positive.")
    with np.errstate(over="ignore"):
        focal_px = focal_mm / pixel_mm
    if not (MIN_FOCAL_PX <= focal_px <= MAX_FOCAL_PX):
        raise DatasetError(f"{split}: focal {focal_mm:g} mm over pixelSize {pixel_mm:g} mm is {focal_px:g} px, not "
                           f"a camera's ({MIN_FOCAL_PX:g}–{MAX_FOCAL_PX:g} px; York Urban's is 674.9).")
    if not (np.abs(pp) <= MAX_COORDINATE_PX).all():
        raise DatasetError(f"{split}: the principal point pp {tuple(float(v) + 1 for v in pp)} lies beyond "
                           f"{MAX_COORDINATE_PX:g} px; it is in pixels of the images (York Urban's: 307.6, 251.3).")
    names = _yud_names(root)
    subsets = _yud_subsets(root, len(names))
    items = []
    for name, subset in zip(names, subsets):
        folder = root / name
        image = folder / f"{name}.jpg"
        gt_file = folder / f"{name}GroundTruthVP_CamParams.mat"
        try:
            vp = _yud_vp(gt_file)
        except DatasetError as exc:                     # this image's annotation only: the others go on
            items.append(Item(name, image, None, GroundTruth(), subset=subset, problem=str(exc)))
            continue
        up = np.array([vp[0, 1], -vp[1, 1], vp[2, 1]])  # column 2, y flipped to y down
        if up[1] > 0:
            up = -up                                    # the world's up: up_y < 0 in the image frame
        items.append(Item(name, image, None, GroundTruth(
            focal_px=focal_px, up=tuple(float(v) for v in up), yud_vp=vp,
            principal_point=(float(pp[0]), float(pp[1]))), subset=subset))
    return items


_READERS = {"gsv": read_gsv, "synthetic": read_gsv, "hlw": read_hlw, "holicity": read_holicity,
            "ecd": read_ecd, "yud": read_yud}


def read_dataset(dataset: str, root: str | Path, split: str | Path | None = None) -> tuple[list[Item], Path]:
    """The items of ``dataset`` under ``root`` and the split file used."""
    if dataset not in _READERS:
        raise DatasetError(f"unknown dataset {dataset!r}; choose one of {DATASETS}.")
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"dataset root {root} is not a folder; check --root.")
    path = find_split(dataset, root, split)
    items = _READERS[dataset](root, path)
    if not items:
        raise DatasetError(f"{path} lists no images; check the file.")
    if all(item.problem for item in items):             # not one image's file: the layout is wrong
        raise DatasetError(f"none of the {len(items)} annotations could be read; the first: {items[0].problem}")
    return items, path


MAX_LINE_FILE_BYTES = 1 << 24       # 16 MiB: ~300 000 segments; np.loadtxt takes ~8× a file's size in memory


def read_segments(path: Path | None) -> np.ndarray:
    """A line file (``x1,y1,x2,y2[,…]`` per row; UTF-8, a byte-order mark allowed) → float64 ``[N, 4]`` px."""
    if path is None:
        raise DatasetError("this dataset ships no line files; drop --official-lines to detect segments with LSD.")
    if not Path(path).is_file():
        raise DatasetError(f"line file {path} not found; drop --official-lines to detect segments with LSD.")
    size = Path(path).stat().st_size
    if size == 0:
        return np.zeros((0, 4))
    if size > MAX_LINE_FILE_BYTES:
        raise DatasetError(f"{path} is {size} bytes, more than a line file's {MAX_LINE_FILE_BYTES} (the official ones "
                           "hold a few hundred segments); drop --official-lines to use LSD.")
    try:
        with _open_text(path, newline=None) as fh, warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)        # "input contained no data": zero segments
            segs = np.loadtxt(fh, delimiter=",", usecols=range(4), ndmin=2, dtype=np.float64)
    except UnicodeDecodeError:
        raise DatasetError(f"{path} is not UTF-8 text; expected rows x1,y1,x2,y2.") from None
    except ValueError:
        raise DatasetError(f"{path}: expected rows x1,y1,x2,y2; drop --official-lines to use LSD.") from None
    if not np.isfinite(segs).all() or (np.abs(segs) > MAX_COORDINATE_PX).any():
        raise DatasetError(f"{path}: a segment's endpoint is not a finite number within {MAX_COORDINATE_PX:g} px.")
    return segs
