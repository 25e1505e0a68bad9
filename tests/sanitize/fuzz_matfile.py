"""Fuzz the MATLAB annotation reader (atheris): mutated MAT v5 files, as scipy writes them, through the
structure check and scipy's ``loadmat``.

``matfile.from_bytes`` must return the variables or raise a one-line DatasetError; ``numbers`` and
``strings`` on what it returns likewise. A crash (scipy's C reader segfaults on some structures the check
must refuse), a hang or any other exception is a bug.
Usage (from the checkout's root): python -m tests.sanitize.fuzz_matfile -max_total_time=60
"""
from __future__ import annotations

import io
import sys
from pathlib import Path

import atheris
import numpy as np
from scipy.io import savemat

with atheris.instrument_imports():
    from runtime.errors import DatasetError
    from runtime.evaluation import matfile

NAMES = ("vp", "names", "index")
PATH = Path("fuzz.mat")


def _seed(compress: bool) -> bytes:
    """A file holding the three layouts the York Urban DB uses: a 3×3 double, a cell of strings, indices."""
    cells = np.empty((2, 1), dtype=object)
    cells[0, 0], cells[1, 0] = "P1020171\\", "P1020826\\"
    buf = io.BytesIO()
    savemat(buf, {"vp": np.eye(3), "names": cells, "index": np.arange(1, 4)[:, None]}, do_compression=compress)
    return buf.getvalue()


SEEDS = (_seed(False), _seed(True))


@atheris.instrument_func
def one_input(data: bytes) -> None:
    fdp = atheris.FuzzedDataProvider(data)
    blob = bytearray(SEEDS[fdp.ConsumeIntInRange(0, 1)])
    for _ in range(fdp.ConsumeIntInRange(0, 8)):       # flip bytes of the valid file (its header kept mostly)
        blob[fdp.ConsumeIntInRange(116, len(blob) - 1)] = fdp.ConsumeIntInRange(0, 255)
    if fdp.ConsumeBool():
        blob = blob[:fdp.ConsumeIntInRange(0, len(blob))]
    blob += fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 64))
    try:
        mat = matfile.from_bytes(bytes(blob), PATH, NAMES)
    except DatasetError as exc:
        assert "\n" not in str(exc), exc
        return
    for key in mat:
        for check in (lambda: matfile.numbers(mat, key, None, PATH), lambda: matfile.strings(mat, key, PATH)):
            try:
                check()
            except DatasetError as exc:
                assert "\n" not in str(exc), exc


if __name__ == "__main__":
    atheris.Setup(sys.argv, one_input)
    atheris.Fuzz()
