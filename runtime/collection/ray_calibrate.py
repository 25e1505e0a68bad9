"""Calibrating a collection on a Ray cluster: Ray Data streams the inputs through a pool of calibrator actors.

>>> summary = calibrate_dataset(["photos/"], "sofi.onnx", out="results.parquet", actors=4)
>>> summary.table().to_pandas()

Pipeline: the inputs (files and folders, expanded on the driver into keyed work items;
or a Ray Dataset with a ``path`` column and optionally the encoded ``bytes``, e.g.
``ray.data.read_binary_files(..., include_paths=True)``) → ``map_batches`` on a
fixed ``ActorPoolStrategy`` pool of ``CalibratorWorker`` actors (each opens the model
once, with ``threads_per_actor`` threads, and reserves that many CPUs) in batches of
``batch_size`` (default: the model's fixed batch, else 8) → rows streamed back to the
driver (``iter_batches``), which writes them as part files (``results.PartWriter``).

Why the driver writes: the rows are small (≈ 0.5 kB), so one writer costs nothing; it
needs no storage shared with the workers; it is where each input's row is checked in
exactly once, whatever Ray retried; and it makes the run resumable (the keys already
in the output folder are left out of the next run's dataset). So ``calibrate_dataset``
executes and returns a ``Summary`` (its ``table()`` reads the result); the lazy,
unwritten ``ray.data.Dataset`` of rows, to compose with other Ray Data steps, is
``calibration_dataset``.

Faults: actors are created with ``max_restarts=-1`` and their tasks with
``max_task_retries`` (Ray reruns a batch whose actor died and came back). When an
execution still fails (an actor killed for good, a node lost), the rows already
received are kept, and a new execution is started for the inputs not yet written, each
alone (a block and a batch of one, one task at a time per actor, a failed task skipped), up
to ``max_attempts`` executions: an input whose task failed on every try then gets a
``WorkerCrashed`` error row and holds back no other. A Dataset's inputs, or more than
``MAX_BLOCKS`` left, are retried in batches of one without that isolation. Inputs still
missing then are listed in ``Summary.pending`` (rerun to retry them); nothing is written twice.

Ray, Ray Data and pyarrow come with the ``ray`` extra and are imported only here (and
in the modules this one loads); ``require_ray`` says which extra to install.
"""
from __future__ import annotations

import contextlib
import hashlib
import logging
import math
import operator
import os
import socket
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from runtime.collection.inputs import WorkItem, list_work
from runtime.collection.progress import Progress, Summary
from runtime.collection.results import PartWriter, ResultsFolder, canonical_key
from runtime.collection.rows import KEY, error_row, rows_to_table
from runtime.collection.worker import CalibratorWorker, make_calibrator, shipped_path
from runtime.pipeline.image import MAX_PIXELS
from runtime.pipeline.limits import check_max_pixels, is_integer
from runtime.errors import CollectionError, MissingExtraError, ModelRunError, SofiEdgeError
from runtime.pipeline.sources import is_utf8, printable

RAY_EXTRA = "pip install 'sofi-edge[ray]'"
DEFAULT_BATCH = 8
SHIP_MAX_BYTES = 1 << 30          # "auto" ships models up to 1 GiB through the object store
MAX_BLOCKS = 10_000               # input blocks of the path list (a block is about one batch)
TASK_RETRIES = 2                  # Ray reruns of a batch whose actor died (then our own restart)
WORKER_CRASHED = "WorkerCrashed"   # the error_type of an input that killed its worker each time
RECORD_VERSION = 2                 # 2: the engine, precision and pixel limit recorded where not the defaults
log = logging.getLogger("sofi_edge.collection")
RESULT_OPTIONS = ("protocol", "selection", "seed", "lines", "on_unreliable", "params", "ensemble", "focal_px",
                  "principal_point", "focal_sigma", "exif")


def require_ray():
    """The ``ray`` module with Ray Data and pyarrow, or MissingExtraError naming the extra to install."""
    try:
        import pyarrow  # noqa: F401
        import ray
        import ray.data  # noqa: F401
    except ImportError as exc:
        raise MissingExtraError(f"--ray needs Ray Data and pyarrow, which are not installed ({exc}); "
                                f"install the extra: {RAY_EXTRA}") from None
    return ray


def connect(address: str | None = None) -> bool:
    """Join the Ray cluster at ``address`` unless Ray is already initialised; True when this call did it.

    ``address``: None or "default" (Ray's own discovery: ``RAY_ADDRESS``, else a cluster started
    on this machine with ``ray start``, else a new local one), "local" (always a new local
    instance), "auto" (a running cluster, else an error), or ``host:port`` / ``ray://host:port``.
    """
    ray = require_ray()
    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = {"log_to_driver": False, "configure_logging": False}
    env = source_tree_env()
    if env:
        kwargs["runtime_env"] = env
    if address in (None, "", "default"):
        kwargs["include_dashboard"] = False
    elif address == "local":
        kwargs.update(address="local", include_dashboard=False)
    else:
        kwargs["address"] = address
        _check_reachable(address)
    if address in (None, "", "default", "auto") and os.environ.get("RAY_ADDRESS"):
        _check_reachable(os.environ["RAY_ADDRESS"], source="RAY_ADDRESS")   # Ray reads it first, and waited on it
    try:
        ray.init(**kwargs)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise CollectionError(f"cannot join the Ray cluster at {address!r}: {str(exc).rstrip('.')}. Start one with "
                              "`ray start --head`, or use --ray local for a one-machine run.") from exc
    return True


def _check_reachable(address: str, timeout: float = 5.0, source: str | None = None) -> None:
    """Refuse a ``host:port`` (or ``ray://host:port``) that takes no connection: ``ray.init`` waited on one
    for minutes before saying so. ``source``: where the address came from, when not the caller."""
    if "://" in address and not address.startswith("ray://"):
        return                                   # e.g. a jobs API's http:// address: Ray's own message
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit() or not host:
        return                                   # "auto", a name Ray resolves itself: Ray's own message
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            pass
    except (OSError, ValueError) as exc:
        given = f" ({source})" if source else ""
        raise CollectionError(f"cannot join the Ray cluster at {address!r}{given}: nothing answers there "
                              f"({getattr(exc, 'strerror', None) or exc}). Start one with `ray start --head`, "
                              "or use --ray local for a one-machine run.") from None


def source_tree_env() -> dict[str, Any]:
    """A ``runtime_env`` that lets workers import the project when it runs from a source tree.

    An installed ``sofi-edge`` (``pip install 'sofi-edge[ray]'`` on every node) needs nothing;
    a checkout is put on the workers' ``PYTHONPATH`` (the same path must exist on every node:
    a shared folder, or ``ray job submit --working-dir``).
    """
    from importlib import metadata

    try:
        metadata.distribution("sofi-edge")
        return {}
    except metadata.PackageNotFoundError:
        root = str(Path(__file__).resolve().parents[2])
        return {"env_vars": {"PYTHONPATH": root}}


def _quiet_ray_data(ray) -> None:
    """Our progress line replaces Ray Data's bars and execution banners."""
    logging.getLogger("ray.data").setLevel(logging.ERROR)
    ctx = ray.data.DataContext.get_current()
    ctx.enable_progress_bars = False
    ctx.print_on_execution_start = False


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _as_json(key: str, value: Any) -> Any:
    """An option's value as the results folder's JSON holds it (and reads it back): the parameters' repr, the
    camera's numbers as floats (numpy scalars and arrays included)."""
    if value is None:                                 # an option given as None is its default
        return None
    if key == "params":
        return repr(value)
    if key in ("focal_px", "focal_sigma"):
        return float(value)
    if key == "principal_point":
        return [float(v) for v in value]
    return value


class _Model:
    """The model side of a run, checked on the driver before any worker starts."""

    def __init__(self, ray, model: str | Path | None, options: dict[str, Any], ship: bool | str) -> None:
        self.name = None if model is None else str(model)
        if self.name is not None and not is_utf8(self.name):   # every row records it as a Parquet string
            raise CollectionError(f"the model's name {printable(self.name)} is not valid UTF-8, which the rows' "
                                  "model_file column cannot hold; rename the file.")
        # Opening it here gives a clear error (missing file, no metadata, custom op not built) at once,
        # instead of every actor dying in its constructor.
        probe = make_calibrator(self.name, None if model is None else Path(model), 1,
                                options if model is None else {**options, "providers": "cpu"})
        self.fixed_batch = getattr(getattr(probe, "model", None), "batch_size", None)
        del probe
        self.digest = None if model is None else _digest(Path(model))
        self.ref = None
        if model is not None:
            size = Path(model).stat().st_size
            if ship is True or (ship == "auto" and size <= SHIP_MAX_BYTES):
                # The ref must stay alive for the whole run: restarted actors fetch it again.
                self.ref = (ray.put(Path(model).read_bytes()), self.digest)

    def check_on_worker(self, ray, threads: int, gpus: float, options: dict[str, Any],
                        max_pixels: int | None) -> None:
        """Construct one worker as the pool will (on a worker, with its resources and the real providers)
        and raise what it raises: the probe above opens the model on the driver's CPU, so a provider the
        workers lack (``cuda`` without a GPU) killed every actor in its constructor, which Ray retried as a
        crash (hundreds of lines of tracebacks, exit 1) where the single-process CLI gives one line, exit 2."""
        if self.name is None:
            return                         # the classical calibrator was built above with these options
        probe = ray.remote(_construct_worker).options(num_cpus=threads, num_gpus=gpus or None, max_retries=0)
        try:
            ray.get(probe.remote({"model": self.name, "model_ref": self.ref, "threads": threads, "options": options,
                                  "include_lines": False, "max_pixels": max_pixels}))
        except ray.exceptions.RayError as exc:        # the task's own error, or its worker died
            cause = getattr(exc, "cause", None)
            if isinstance(cause, SofiEdgeError):
                raise type(cause)(f"on a Ray worker: {cause}") from None
            raise CollectionError(f"a Ray worker cannot open the model {self.name}: "
                                  f"{str(exc).strip().splitlines()[-1][:600]}") from None

    def identity(self, options: dict[str, Any], include_lines: bool,
                 max_pixels: int | None = MAX_PIXELS) -> dict[str, Any]:
        """What decides the rows' values (checked when a run resumes into the same folder). The engine, the
        precision and the pixel limit only where not the defaults (``as_older_record`` for version-1 folders)."""
        chosen = {k: _as_json(k, v) for k, v in sorted(options.items()) if k in RESULT_OPTIONS}
        # Recorded since version 2, where not the defaults: another engine's rows differ in their last digits,
        # bf16 in more, and a lower pixel limit turns inputs into error rows.
        for key, default in (("engine", "auto"), ("precision", "f32")):
            if options.get(key) not in (None, default):
                chosen[key] = options[key]
        if self.name is None:
            # Always recorded for the classical calibrator: a folder written before it read EXIF (no key) or
            # without it must not be resumed with it, and exif=True is the default spelled out.
            chosen["exif"] = True if options.get("exif") is None else bool(options["exif"])
        record = {"version": RECORD_VERSION, "calibrator": "classical" if self.name is None else "model",
                  "model_sha256": self.digest, "options": chosen, "include_lines": bool(include_lines)}
        if max_pixels != MAX_PIXELS:
            record["max_pixels"] = max_pixels
        return record


def _construct_worker(kwargs: dict[str, Any]) -> None:
    """A Ray task: build the actors' calibrator once (``_Model.check_on_worker``); an error names the model
    by the user's path, not by the node's shipped copy."""
    try:
        CalibratorWorker(**kwargs)
    except SofiEdgeError as exc:
        if kwargs["model_ref"] is None:
            raise
        raise type(exc)(str(exc).replace(str(shipped_path(kwargs["model_ref"][1])), kwargs["model"])) from None


def as_older_record(record: dict[str, Any], identity: dict[str, Any]) -> dict[str, Any]:
    """``identity`` as a folder's older ``record`` would hold it: version 1 recorded no engine, precision or
    pixel limit, so a folder it wrote with them resumes (as it did), and then records them."""
    if record.get("version") != 1:
        return identity
    options = {k: v for k, v in identity.get("options", {}).items() if k not in ("engine", "precision")}
    return {**{k: v for k, v in identity.items() if k != "max_pixels"}, "version": 1, "options": options}


def comparable_identity(identity: dict[str, Any]) -> dict[str, Any]:
    """``identity`` without what does not decide a model run's rows: the seed draws segments only for the
    "official" selection, so a folder written with a seed and the deterministic selection (which the CLI
    took before it refused that seed) resumes without it."""
    options = identity.get("options")
    if identity.get("calibrator") == "model" and isinstance(options, dict) and options.get("selection") != "official":
        return {**identity, "options": {k: v for k, v in options.items() if k != "seed"}}
    return identity


def _batch_size(batch_size: int | None, model: "_Model") -> int:
    """The images per model call: ``batch_size``, else the model's fixed batch, else ``DEFAULT_BATCH``."""
    if batch_size is None:
        return int(model.fixed_batch or DEFAULT_BATCH)
    if not _is_count(batch_size):            # 0 was taken as "default"
        raise CollectionError(f"batch size ({batch_size!r}) must be an integer >= 1.")
    return operator.index(batch_size)


def _is_count(value) -> bool:
    """Whether ``value`` is an integer (numpy's too, not a bool) >= 1."""
    return is_integer(value) and value >= 1


def _cluster_check(ray, actors: int | None, threads: int, gpus: float, dataset: bool = False) -> int:
    """The pool's size (default: every CPU, less one for a Dataset's own tasks), checked against the cluster's
    CPUs and GPUs."""
    cpus = int(ray.cluster_resources().get("CPU", 0))
    if threads < 1:
        raise CollectionError(f"threads per actor ({threads}) must be >= 1.")
    if not (isinstance(gpus, (int, float)) and math.isfinite(gpus) and gpus >= 0):
        raise CollectionError(f"GPUs per actor ({gpus}) must be a number >= 0.")
    # A Dataset's reads (and the step that drops its inputs already done) are tasks that need a CPU each:
    # with every CPU held by an actor they never ran, and the run waited for ever.
    spare = 1 if dataset else 0
    if actors is None:
        actors = max(1, (cpus - spare) // threads)
    if actors < 1:
        raise CollectionError(f"actors ({actors}) and threads per actor ({threads}) must be >= 1.")
    if actors * threads > cpus - spare:
        beside = " and the Dataset's read tasks 1 more" if spare else ""
        raise CollectionError(f"{actors} actor(s) × {threads} thread(s) need {actors * threads} CPUs{beside}, but the "
                              f"Ray cluster has {cpus}; lower --actors or --threads-per-actor, or add nodes.")
    have = ray.cluster_resources().get("GPU", 0)
    if gpus and actors * gpus > have:
        raise CollectionError(f"{actors} actor(s) × {gpus} GPU(s) need more than the cluster's {have:g} GPU(s).")
    return actors


def _keyed(batch: dict[str, np.ndarray], done: frozenset, base: str | None = None) -> dict[str, np.ndarray]:
    """A user Dataset's batch (its ``path`` column checked by ``_resolve``) → the worker's columns,
    without the inputs already done (``done``: keys as ``canonical_key`` makes them with ``base``)."""
    paths = np.array([str(p) for p in batch["path"]], dtype=object)
    keep = np.array([canonical_key(p, base) not in done for p in paths], dtype=bool)
    out = {"index": np.full(int(keep.sum()), -1, np.int64), "input": paths[keep], "path": paths[keep]}
    if "bytes" in batch:
        out["bytes"] = batch["bytes"][keep]
    return out


def _source(ray, inputs, written: PartWriter | None, batch_size: int):
    """(dataset of the inputs ``written`` has no row of, their count or None for a user Dataset)."""
    if isinstance(inputs, ray.data.Dataset):
        done = frozenset(written.keys) if written is not None else frozenset()
        return inputs.map_batches(_keyed, fn_kwargs={"done": done, "base": getattr(written, "base", None)},
                                  batch_format="numpy", batch_size=None), None
    pending: list[WorkItem] = [w for w in inputs if written is None or not written.has(w.key)]
    blocks = min(MAX_BLOCKS, max(1, math.ceil(len(pending) / batch_size)))
    items = [{"index": w.index, "input": w.key, "path": w.path} for w in pending]
    return ray.data.from_items(items, override_num_blocks=blocks), len(pending)


def _map(ds, model: _Model, *, actors: int, threads: int, batch_size: int, options: dict[str, Any],
         include_lines: bool, gpus: float, max_pixels: int | None = MAX_PIXELS, isolate: bool = False):
    """The rows of ``ds`` from a pool of calibrator actors. ``isolate``: one task at a time per actor (a
    crash then takes down only the task that caused it, not the others queued on that actor)."""
    ray = require_ray()
    pool = ray.data.ActorPoolStrategy(size=actors, max_tasks_in_flight_per_actor=1 if isolate else None)
    with warnings.catch_warnings():
        # Ray 2.61 has no named parameter for these yet; its default max_task_retries=-1 would retry
        # forever a batch whose input crashes the worker process, so it is bounded here.
        warnings.simplefilter("ignore", category=DeprecationWarning)
        return ds.map_batches(
            CalibratorWorker, batch_size=batch_size, batch_format="numpy",
            compute=pool, num_cpus=threads, num_gpus=gpus or None,
            fn_constructor_kwargs={"model": model.name, "model_ref": model.ref, "threads": threads,
                                   "options": options, "include_lines": include_lines, "max_pixels": max_pixels},
            max_restarts=-1, max_task_retries=TASK_RETRIES)


def run_is_relative(work, failed_rows: list[dict]) -> bool | None:
    """Whether a path list's inputs (its work items and error rows) include a path relative to the working
    directory; None for a Dataset, whose paths are known only as it runs."""
    if not isinstance(work, list):
        return None
    return any(not Path(key).is_absolute() for key in [w.key for w in work] + [r[KEY] for r in failed_rows])


@contextlib.contextmanager
def _errored_blocks_skipped(ray, skip: bool):
    """Ray Data's ``max_errored_blocks`` at -1 (a block whose task kept failing is left out, the execution
    goes on) while ``skip``; as it was afterwards."""
    context = ray.data.DataContext.get_current()
    before = context.max_errored_blocks
    if skip:
        context.max_errored_blocks = -1
    try:
        yield
    finally:
        context.max_errored_blocks = before


def _resolve(inputs, ray):
    """(work items or the user's Dataset, error rows for bad paths)."""
    if isinstance(inputs, ray.data.Dataset):
        columns = inputs.columns()
        if "path" not in columns:
            raise CollectionError(f"the input Dataset needs a 'path' column (the key of each input), not {columns}; "
                                  "e.g. ray.data.read_binary_files(..., include_paths=True).")
        return inputs, []
    if isinstance(inputs, (str, Path)):
        inputs = [inputs]
    return list_work(inputs)


def calibration_dataset(inputs, model: str | Path | None = None, *, actors: int | None = None,
                        threads_per_actor: int = 1, batch_size: int | None = None,
                        options: dict[str, Any] | None = None, include_lines: bool = False,
                        gpus_per_actor: float = 0, ship_model: bool | str = "auto", ray_address: str | None = None,
                        max_pixels: int | None = MAX_PIXELS):
    """The lazy ``ray.data.Dataset`` of result rows (``rows.COLUMNS``) of ``inputs``; nothing is written.

    Same inputs and options as ``calibrate_dataset``. Bad paths and videos are error rows
    of the dataset too. The plan holds the shipped model's ObjectRef, so it lives as long as the dataset.
    """
    ray = require_ray()
    connect(ray_address)
    options = dict(options or {})
    work, failed = _resolve(inputs, ray)
    m = _Model(ray, model, options, ship_model)
    size = _batch_size(batch_size, m)
    ds, _ = _source(ray, work, None, size)
    ds = _map(ds, m, actors=_cluster_check(ray, actors, threads_per_actor, gpus_per_actor, not isinstance(work, list)),
              threads=threads_per_actor, batch_size=size, options=options, include_lines=include_lines,
              gpus=gpus_per_actor, max_pixels=check_max_pixels(max_pixels))
    return ds.union(ray.data.from_arrow(rows_to_table(failed))) if failed else ds


def calibrate_dataset(inputs, model: str | Path | None = None, *, out: str | Path, actors: int | None = None,
                      threads_per_actor: int = 1, batch_size: int | None = None,
                      options: dict[str, Any] | None = None, include_lines: bool = False,
                      gpus_per_actor: float = 0, ship_model: bool | str = "auto", ray_address: str | None = None,
                      part_rows: int = 256, part_seconds: float = 30.0, max_attempts: int = 3,
                      progress: bool = True, on_batch: Callable[[Summary], None] | None = None,
                      max_pixels: int | None = MAX_PIXELS) -> Summary:
    """Calibrate ``inputs`` on Ray and write one row per input to the folder ``out``; resumable.

    ``inputs``: files and folders (folders recursively, image types only), or a Ray Dataset
    with a ``path`` column and optionally ``bytes``. ``model``: an exported ONNX file, or None
    for the classical calibrator. ``out``: ``*.parquet`` or ``*.jsonl`` folder of part files;
    rerunning into it skips what it holds. ``actors`` (default: cluster CPUs //
    ``threads_per_actor``), ``threads_per_actor`` (CPUs each actor reserves and gives to
    onnxruntime and OpenCV), ``batch_size`` (default: the model's fixed batch, else 8),
    ``gpus_per_actor``. ``options``: calibrator keyword arguments (``providers``, ``protocol``,
    ``selection``, ``seed``, ``lines``, ``custom_ops``; classical: ``lines``, ``on_unreliable``,
    ``params``). ``ship_model``: "auto" (through the object store when ≤ 1 GiB), True, or False
    (the path must then be readable on every node). A part is written every ``part_rows`` rows or
    ``part_seconds``. ``on_batch(summary)`` is called after each batch of rows arrives. ``max_pixels``:
    larger images are refused before decoding, as ``sofi-edge calibrate --max-pixels`` (None: no limit).
    """
    ray = require_ray()
    connect(ray_address)
    _quiet_ray_data(ray)
    options = dict(options or {})
    work, failed_rows = _resolve(inputs, ray)
    m = _Model(ray, model, options, ship_model)
    size = _batch_size(batch_size, m)
    max_pixels = check_max_pixels(max_pixels)
    if not _is_count(part_rows):
        raise CollectionError(f"rows per part ({part_rows!r}) must be an integer >= 1.")
    n_actors = _cluster_check(ray, actors, threads_per_actor, gpus_per_actor, not isinstance(work, list))
    m.check_on_worker(ray, threads_per_actor, gpus_per_actor, options, max_pixels)
    folder = ResultsFolder(out)
    identity = m.identity(options, include_lines, max_pixels)
    # A row is found again by its input's path as given: from another folder, photos/x.jpg is another file,
    # and its row (the first folder's photo) was taken as done. A Dataset's paths are known only as it runs.
    base = folder.open(identity, comparable_identity, run_is_relative(work, failed_rows), as_older_record)
    run = None
    try:
        run = _Run(folder, work, failed_rows, part_rows, part_seconds, progress, on_batch, base)

        def mapped(batch: int, isolate: bool):
            return _map(_source(ray, work, run.writer, batch)[0], m, actors=n_actors, threads=threads_per_actor,
                        batch_size=batch, options=options, include_lines=include_lines, gpus=gpus_per_actor,
                        max_pixels=max_pixels, isolate=isolate)

        for attempt in range(1, max_attempts + 1):
            if run.is_list and not _missing(work, run.writer):
                break                             # complete: finish() says so for a list
            run.summary.attempts = attempt
            # After a failed execution, every input alone (a block and a batch of one, one task at a time per
            # actor, a failed block skipped rather than fatal): an input that crashes its worker on each of
            # Ray's retries holds back only itself, and gets the row that says so.
            isolate = attempt > 1 and run.is_list and len(_missing(work, run.writer)) <= MAX_BLOCKS
            try:
                with _errored_blocks_skipped(ray, isolate):
                    run.execute(mapped(size if attempt == 1 else 1, isolate))
                if isolate:
                    run.crashed(TASK_RETRIES + 1)
                break
            except ray.exceptions.RayError as exc:
                run.writer.flush()
                left = f"; {len(_missing(work, run.writer))} input(s) not yet written" if run.is_list else ""
                again = "starting again" if attempt < max_attempts else f"giving up after {max_attempts} executions"
                log.warning("a Ray worker failed (%s: %s)%s; %s", type(exc).__name__,
                            str(exc).splitlines()[0][:200], left, again)
        return run.finish()
    finally:
        if run is not None:
            run.writer.flush()            # complete rows are kept, even on Ctrl-C
        folder.close()


class _Run:
    """The driver side of one ``calibrate_dataset`` call: the writer, the counts, the progress line."""

    def __init__(self, folder: ResultsFolder, work, failed_rows: list[dict], part_rows: int, part_seconds: float,
                 progress: bool, on_batch: Callable[[Summary], None] | None, base: str | None = None) -> None:
        self.folder, self.work, self.on_batch, self.start = folder, work, on_batch, time.monotonic()
        self.is_list = isinstance(work, list)
        self.relative_noted = False
        written, failed_before = folder.scan()
        self.writer = PartWriter(folder, written, part_rows, part_seconds, base)
        if self.is_list:
            canonical = self.writer.canonical
            listed = {canonical(w.key) for w in work} | {canonical(r[KEY]) for r in failed_rows}
            written = self.writer.keys & listed
            failed_before = {canonical(k) for k in failed_before} & listed
        total = len(work) + len(failed_rows) if self.is_list else None
        self.summary = Summary(out=folder.path, total=total or 0, skipped=len(written))
        self.failed_before = len(failed_before)
        self.bar = Progress(total, progress)
        self.writer.add(failed_rows)              # bad paths and videos: rows without a worker
        self._count()

    def _count(self) -> None:
        s, w = self.summary, self.writer
        s.computed, s.failed, s.duplicates, s.parts = w.rows, w.failed, w.duplicates, list(w.parts)
        s.failed_total = self.failed_before + w.failed
        s.seconds = time.monotonic() - self.start

    def execute(self, ds) -> None:
        """Drain one execution of ``ds`` into the writer (raises the RayError that stops it)."""
        batches = ds.iter_batches(batch_size=None, batch_format="pyarrow")
        try:
            for batch in batches:
                rows = batch.to_pylist()
                broken = next((r for r in rows if r["error_type"] == ModelRunError.__name__), None)
                if broken is not None:
                    # The model, not an input, is broken (the single-process CLI stops on it with exit 2): the
                    # rows it spoiled are not written, so a rerun with a mended model computes them.
                    self.writer.add([r for r in rows if r["error_type"] != ModelRunError.__name__])
                    raise ModelRunError(broken["error"])
                if not self.is_list and not self.relative_noted and any(not os.path.isabs(r[KEY]) for r in rows):
                    self.folder.note_relative(os.getcwd())     # a Dataset's relative paths: from now on, here
                    self.relative_noted = True
                self.writer.add(rows)
                self._count()
                self.bar.update(self.summary.skipped + self.writer.rows, self.summary.failed_total)
                if self.on_batch is not None:
                    self.on_batch(self.summary)
            self.summary.complete = True
        finally:
            close = getattr(batches, "close", None)
            if close is not None:
                close()                   # stops the executor and its actors when we leave early

    def crashed(self, tries: int) -> None:
        """Error rows for the inputs an isolating execution left without one: each alone in its block, its task
        failed on every one of Ray's ``tries`` (a worker that died on it, or a task the cluster lost)."""
        rows = [error_row(w.key, w.index, f"{w.key}: its task failed each of the {tries} times it was tried, alone "
                          "(the worker died on it — a crash in a native library, or the memory ran out — or the "
                          "cluster lost it); the input is skipped: delete its row's part to retry it", WORKER_CRASHED)
                for w in self.work if not self.writer.has(w.key)]
        if rows:
            log.warning("%d input(s) failed their task every time (%s); each gets an error row", len(rows),
                        ", ".join(printable(r[KEY]) for r in rows[:5]) + (" …" if len(rows) > 5 else ""))
            self.writer.add(rows)
            self._count()

    def finish(self) -> Summary:
        self.writer.flush()
        self._count()
        self.bar.close()
        s = self.summary
        s.pending = _missing(self.work, self.writer)
        if self.is_list:
            s.complete = not s.pending          # every input has a row, whatever the last execution did
        else:
            s.total = s.skipped + s.computed
        return s


def _missing(work, writer: PartWriter) -> list[str]:
    return [w.key for w in work if not writer.has(w.key)] if isinstance(work, list) else []


def read_results(out: str | Path):
    """The output folder as one ``pyarrow.Table`` (see ``results.read_table``)."""
    from runtime.collection.results import read_table
    return read_table(out)


__all__: Iterable[str] = ("calibrate_dataset", "calibration_dataset", "connect", "read_results", "require_ray")
