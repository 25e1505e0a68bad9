"""One result row per input: the flat, Parquet-friendly form of ``Calibration.to_dict()``.

A row holds the input's key (its path, or the ``path`` column of a Ray Dataset),
its position in the input list (``index``; None for Dataset inputs), and either
the calibration or, for a failed input, ``error`` (the message) and
``error_type`` (the exception class). ``to_dict()``'s nested parts are flattened
so that every column has one Arrow type for every row:

* 3×3 ``K`` → 9 floats row-major, ``horizon_points`` 2×2 → 4 floats; vectors stay lists;
* ``image_size`` → ``image_width``, ``image_height``; ``model`` → ``model_arch``, ``model_file``,
  ``model_engine`` (None for the classical calibrator);
* ``lines`` → ``lines_backend``, ``lines_count``, ``lines_vertical``, ``lines_horizontal``,
  and ``lines_detail`` (JSON: segments, class, score) when lines were asked for;
* ``quality`` (the classical calibrator's) and any key this module does not know → JSON text.

JSON keeps every float exactly (``repr`` round-trips), so ``row_to_record`` rebuilds
``to_dict()`` bit for bit. Pure Python: pyarrow is imported only by ``arrow_schema``.
"""
from __future__ import annotations

import json
from typing import Any

KEY = "input"
SCALARS = ("pitch", "roll", "vfov", "hfov", "focal_px")
VECTORS = ("K", "zenith_vp", "up", "horizon", "horizon_points")
_SHAPES = {"K": 3, "horizon_points": 2}                 # rows of the nested lists that are flattened
_LINE_COUNTS = ("count", "vertical", "horizontal")
_LINE_DETAIL = ("segments", "class", "score")
_KNOWN = set(SCALARS) | set(VECTORS) | {"image_size", "model", "protocol", "lines", "quality"}

#: Column name → Arrow type name (see ``arrow_schema``), in table order.
COLUMNS: dict[str, str] = {
    "index": "int64", KEY: "string", "ok": "bool", "error": "string", "error_type": "string",
    **{name: "float64" for name in SCALARS}, **{name: "list<float64>" for name in VECTORS},
    "image_width": "int64", "image_height": "int64", "model_arch": "string", "model_file": "string",
    "model_engine": "string", "protocol": "string", "lines_backend": "string", "lines_count": "int64", "lines_vertical": "int64",
    "lines_horizontal": "int64", "lines_detail": "string", "quality": "string", "extra": "string",
}


def _empty(key: str, index: int | None) -> dict[str, Any]:
    row = dict.fromkeys(COLUMNS)
    row.update({"index": index, KEY: key})
    return row


def _json(value) -> str:
    return json.dumps(value, allow_nan=False, separators=(",", ":"))


def result_row(key: str, index: int | None, d: dict) -> dict[str, Any]:
    """The row of a calibrated input from its ``to_dict()`` ``d``."""
    row = _empty(key, index)
    row["ok"] = True
    for name in SCALARS:
        row[name] = float(d[name])
    for name in VECTORS:
        value = d[name]
        row[name] = [float(v) for part in value for v in part] if name in _SHAPES else [float(v) for v in value]
    row["image_width"], row["image_height"] = (int(v) for v in d["image_size"])
    row["model_arch"], row["model_file"] = d["model"]["arch"], d["model"]["file"]
    row["model_engine"] = d["model"].get("engine")
    row["protocol"] = d["protocol"]
    lines = d["lines"]
    row["lines_backend"] = lines["backend"]
    for name in _LINE_COUNTS:
        row[f"lines_{name}"] = int(lines[name])
    detail = {k: lines[k] for k in _LINE_DETAIL if k in lines}
    row["lines_detail"] = _json(detail) if detail else None
    row["quality"] = _json(d["quality"]) if "quality" in d else None
    extra = {k: v for k, v in d.items() if k not in _KNOWN}
    row["extra"] = _json(extra) if extra else None
    return row


def error_row(key: str, index: int | None, exc: BaseException | str, error_type: str | None = None) -> dict[str, Any]:
    """The row of a failed input: its message and the exception's class name."""
    from runtime.pipeline.sources import printable

    row = _empty(key, index)
    row["ok"] = False
    row["error"] = printable(str(exc))            # a message may quote a name that is not UTF-8
    row["error_type"] = error_type or type(exc).__name__
    return row


def row_to_record(row: dict[str, Any]) -> dict[str, Any]:
    """``{"input", "index", "error", "error_type"}`` plus, when ok, the exact ``to_dict()`` fields."""
    head = {KEY: row[KEY], "index": row["index"], "error": row["error"], "error_type": row["error_type"]}
    if not row["ok"]:
        return head
    d: dict[str, Any] = {name: row[name] for name in SCALARS}
    for name in VECTORS:
        flat, n = list(row[name]), _SHAPES.get(name)
        if n:
            width = len(flat) // n
            flat = [flat[i * width:(i + 1) * width] for i in range(n)]
        d[name] = flat
    d["image_size"] = [row["image_width"], row["image_height"]]
    d["model"] = {"arch": row["model_arch"], "file": row["model_file"],
                  **({"engine": row["model_engine"]} if row.get("model_engine") else {})}
    d["protocol"] = row["protocol"]
    lines = {"backend": row["lines_backend"], **{k: row[f"lines_{k}"] for k in _LINE_COUNTS}}
    if row["lines_detail"]:
        lines.update(json.loads(row["lines_detail"]))
    d["lines"] = lines
    if row["quality"]:
        d["quality"] = json.loads(row["quality"])
    if row["extra"]:
        d.update(json.loads(row["extra"]))
    return head | d


def record_to_row(record: dict[str, Any]) -> dict[str, Any]:
    """Inverse of ``row_to_record`` (what a JSON Lines part holds → a flat row)."""
    if record.get("error") is not None:
        return error_row(record[KEY], record["index"], record["error"], record["error_type"])
    d = {k: v for k, v in record.items() if k not in (KEY, "index", "error", "error_type")}
    return result_row(record[KEY], record["index"], d)


def arrow_schema():
    """The ``pyarrow.Schema`` of ``COLUMNS`` (pyarrow comes with the ``ray`` extra)."""
    import pyarrow as pa

    types = {"int64": pa.int64(), "string": pa.string(), "bool": pa.bool_(), "float64": pa.float64(),
             "list<float64>": pa.list_(pa.float64())}
    return pa.schema([pa.field(name, types[kind]) for name, kind in COLUMNS.items()])


def rows_to_table(rows: list[dict[str, Any]]):
    """A ``pyarrow.Table`` of ``rows`` with the fixed schema (an empty list gives an empty table)."""
    import pyarrow as pa

    schema = arrow_schema()
    return pa.Table.from_pydict({name: [r[name] for r in rows] for name in schema.names}, schema=schema)
