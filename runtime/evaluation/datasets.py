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

Values are kept in float64 (the official loaders cast the CSV to float32, a ~1e-6°
difference).
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.evaluation import metrics as M
from runtime.geometry import focal_from_fov
from runtime.errors import DatasetError

DATASETS: tuple[str, ...] = ("gsv", "hlw", "holicity", "synthetic")
DEFAULT_SPLITS: dict[str, tuple[str, ...]] = {
    "gsv": ("gsv_test_20210313.csv", "data_csv/gsv_test_20210313.csv", "../data_csv/gsv_test_20210313.csv"),
    "hlw": ("hlw_test.csv", "data_csv/hlw_test.csv", "../hlw_test.csv", "../../data_csv/hlw_test.csv"),
    "holicity": ("split/test-split.csv", "holicity-test-split.csv", "data_csv/holicity-test-split.csv",
                 "../../data_csv/holicity-test-split.csv"),
    "synthetic": ("synthetic.csv",),
}
SPLIT_SOURCE = {"gsv": "gsv_test_20210313.csv", "hlw": "hlw_test.csv", "holicity": "holicity-test-split.csv"}


@dataclass(frozen=True)
class GroundTruth:
    """One image's annotation, as the dataset gives it (angles in degrees, GSV CSV convention)."""

    pitch: float | None = None
    roll: float | None = None
    focal_px: float | None = None                       # GSV / synthetic
    fov: float | None = None                            # Holicity: vertical FoV, degrees
    horizon_hlw: tuple[float, float, float, float] | None = None   # HLW: x1, y1, x2, y2 centred px, y up
    hvps: np.ndarray | None = None                      # [2, 2] px (GSV / synthetic)

    @property
    def has_camera(self) -> bool:
        return self.pitch is not None

    def camera(self, width: int, height: int) -> tuple[np.ndarray, float, float]:
        """Official ``(up [3], f_n, fovy rad)`` for a ``width × height`` image."""
        if not self.has_camera:
            raise DatasetError("this annotation has only a horizon (HLW); it has no camera to compare with.")
        up = M.gt_up_vector(self.pitch, self.roll)
        if self.fov is not None:
            fovy = np.radians(self.fov)
            return up, focal_from_fov(float(fovy), 2), float(fovy)
        return up, M.normalised_focal(self.focal_px, width, height), M.gt_fovy(self.focal_px, height)

    def horizon_y(self, width: int, height: int) -> np.ndarray:
        """``[2]`` y of the GT horizon at the left and right borders (centred px, y down)."""
        if self.horizon_hlw is not None:
            return M.horizon_y_hlw(*self.horizon_hlw, width)
        up, f_n, _ = self.camera(width, height)
        return M.horizon_y_normalised(M.gt_horizon(up, f_n), width, height)


@dataclass(frozen=True)
class Item:
    """One evaluation image: its official name (CSV ``filename``), files and annotation."""

    name: str
    image: Path
    lines: Path | None
    gt: GroundTruth


def _rows(path: Path) -> list[list[str]]:
    with open(path, newline="") as fh:
        return [row for row in csv.reader(fh) if row and any(cell.strip() for cell in row)]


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
    fix = ("write the set with `sofi-edge synth --out DIR`" if dataset == "synthetic"
           else f"pass --split path/to/{SPLIT_SOURCE[dataset]} (in the SOFI repository's data_csv/)")
    raise DatasetError(f"no {dataset} split file found (tried {tried}); {fix}.")


def _float(row: list[str], i: int, path: Path, line: int) -> float:
    try:
        return float(row[i])
    except (IndexError, ValueError):
        raise DatasetError(f"{path}:{line}: column {i} is not a number ({row!r}); is this a {path.stem} file "
                           "in the official layout (reference/sofi.md §8)?") from None


def read_gsv(root: Path, split: Path) -> list[Item]:
    """The GSV (and synthetic) CSV: image, line file, FoV, pitch, roll, focal, hvp1 x y, hvp2 x y."""
    items = []
    for n, row in enumerate(_rows(split), 1):
        v = [_float(row, i, split, n) for i in range(2, 10)]
        gt = GroundTruth(pitch=v[1], roll=v[2], focal_px=v[3], hvps=np.array(v[4:8]).reshape(2, 2))
        items.append(Item(row[0], root / row[0], root / row[1], gt))
    return items


def read_hlw(root: Path, split: Path) -> list[Item]:
    """``hlw_test.csv``: image, x1, y1, x2, y2 (centred px, y up); lines in ``<image>_line.csv``."""
    items = []
    for n, row in enumerate(_rows(split), 1):
        hl = tuple(_float(row, i, split, n) for i in range(1, 5))
        items.append(Item(row[0], root / row[0], root / row[0].replace(".jpg", "_line.csv"),
                          GroundTruth(horizon_hlw=hl)))
    return items


def read_holicity(root: Path, split: Path) -> list[Item]:
    """Holicity ids → image, ``geo`` npz (pitch, vertical fov; roll 0), line file."""
    wanted = [row[0].strip() for row in _rows(split)]
    filelist = root / "split" / "filelist.txt"
    ids = wanted
    if filelist.is_file() and wanted:
        # The official loader walks filelist.txt and keeps ids whose prefix (length of the first id) is listed.
        keep, width = set(wanted), len(wanted[0])
        ids = [i for i in filelist.read_text().split("\n") if i and i[:width] in keep]
    items = []
    for ident in ids:
        geo = root / "geo" / f"{ident}_camr.npz"
        if not geo.is_file():
            raise DatasetError(f"{geo} not found; --root must be the Holicity folder holding image/, geo/, line/.")
        with np.load(geo) as camr:
            gt = GroundTruth(pitch=float(camr["pitch"]), roll=0.0, fov=float(camr["fov"]))
        items.append(Item(ident, root / "image" / f"{ident}_imag.jpg", root / "line" / f"{ident}_line.csv", gt))
    return items


_READERS = {"gsv": read_gsv, "synthetic": read_gsv, "hlw": read_hlw, "holicity": read_holicity}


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
    return items, path


def read_segments(path: Path) -> np.ndarray:
    """A line file (``x1,y1,x2,y2[,…]`` per row) → float64 ``[N, 4]`` px."""
    if not Path(path).is_file():
        raise DatasetError(f"line file {path} not found; drop --official-lines to detect segments with LSD.")
    if Path(path).stat().st_size == 0:
        return np.zeros((0, 4))
    try:
        return np.loadtxt(path, delimiter=",", usecols=range(4), ndmin=2, dtype=np.float64)
    except ValueError:
        raise DatasetError(f"{path}: expected rows x1,y1,x2,y2; drop --official-lines to use LSD.") from None
