"""Loading the official checkpoints unchanged, strictly, and without trusting pickles by default.

Formats accepted:
* the official training files ``{'model': state_dict, 'optimizer', 'args' | 'cfg', …}``;
* bare state dicts, ``module.`` prefixes (DataParallel), fp16 tensors;
* ``.npz`` files written by ``convert_checkpoint`` (no pickle at all).

SOFI's ``args`` is an ``argparse.Namespace`` holding a numpy float: both are plain data, so
they are allowed in torch's weights-only unpickler. Anything else (CTRL-C's yacs ``CfgNode``)
would need full unpickling, which can run code from the file: that requires ``trust_pickle``.
"""
from __future__ import annotations

import argparse
import contextlib
import math
import os
import pickle
import zipfile
from pathlib import Path

import numpy as np
import torch
from torch import nn

from runtime.archs import ARCH_SPECS, guess_arch
from runtime.errors import SofiEdgeError
from runtime.pipeline.sources import printable
from runtime.provenance import file_sha256  # noqa: F401 - re-exported: onnx_export and callers use it here

from .models.backbone import FrozenBatchNorm2d
from .output_file import check_output_path, temporary_path

STATE_DICT_KEYS = ("model", "state_dict", "model_state_dict")
IGNORED_SUFFIXES = ("total_ops", "total_params")     # thop leftovers the official loader drops too
NPZ_ARCH_KEY = "__sofi_edge_arch__"
# The three models hold 28-83 M numbers (MSCC's shared backbone counted twice): a file declaring more than
# ~3x that is no checkpoint of theirs, and is refused before its data is read (a 522 KB .npz inflated to
# 512 MiB; a 1.6 KB .pth of one expanded tensor became a 1 GB .npz).
MAX_ELEMENTS = 1 << 28
DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64, torch.int64, torch.int32, torch.int16,
          torch.int8, torch.uint8, torch.bool)


class CheckpointError(SofiEdgeError):
    """A checkpoint cannot be read or does not fit the model."""


def _data_only_globals() -> list:
    """Classes that only carry data and may be unpickled without trusting the file."""
    allowed = [argparse.Namespace, np.dtype, np.ndarray]
    allowed += [np.dtype(t).type for t in ("f8", "f4", "f2", "i8", "i4", "b1")]
    allowed += [type(np.dtype(t)) for t in ("f8", "f4", "f2", "i8", "i4", "b1")]
    for name in ("scalar", "_reconstruct"):
        # numpy 2 pickles these as numpy._core.multiarray.*, numpy 1.x (most released training files) as
        # numpy.core.multiarray.*: the same functions under both names.
        allowed += [getattr(np._core.multiarray, name), (getattr(np._core.multiarray, name),
                                                         f"numpy.core.multiarray.{name}")]
    return allowed


def _torch_load(path: Path, trust_pickle: bool):
    if trust_pickle:
        return torch.load(path, map_location="cpu", weights_only=False)
    try:
        with torch.serialization.safe_globals(_data_only_globals()):
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if "Unsupported global" not in str(exc):
            raise CheckpointError(f"cannot read {path} as a PyTorch checkpoint (it does not unpickle); "
                                  "is it a complete .pth file?") from None
        raise CheckpointError(
            f"{path} pickles objects beyond tensors and plain data ({_first_line(exc)}). This is usually the "
            "training config (CTRL-C stores a yacs CfgNode); unpickling it can run code from the file. "
            "If you trust the file, load it with trust_pickle=True (export and convert: --trust-checkpoint), or "
            "convert it once with `sofi-edge convert --trust-checkpoint CKPT OUT.npz` and use the .npz from then on."
        ) from None


def _first_line(exc: Exception) -> str:
    text = str(exc).strip().splitlines()
    for line in text:
        if "Unsupported global" in line:
            return line.strip().removeprefix("WeightsUnpickler error: ")
    return text[-1].strip() if text else type(exc).__name__


def read_state_dict(path: str | Path, trust_pickle: bool = False) -> dict[str, torch.Tensor]:
    """The raw ``{key: tensor}`` of a checkpoint file, in float32, prefixes stripped."""
    path = Path(path)
    if not path.is_file():                      # a FIFO would block the read, a folder is no file
        raise CheckpointError(f"checkpoint not found: {path}" if not path.exists() else
                              f"checkpoint {path} is not a regular file (a folder, FIFO or device); name the file")
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as data:
                _check_npz_headers(data, path)
                sd = {k: torch.from_numpy(np.array(data[k])) for k in data.files if k != NPZ_ARCH_KEY}
        except CheckpointError:
            raise
        except Exception as exc:
            raise CheckpointError(f"cannot read {path} as a .npz tensor file: {exc}") from None
    else:
        try:
            _check_torch_zip(path)
        except OSError as exc:                  # EIO, EACCES: /proc/self/mem raised a traceback
            raise CheckpointError(f"cannot read {path} ({exc.strerror or exc}).") from None
        try:
            obj = _torch_load(path, trust_pickle)
        except CheckpointError:
            raise
        except Exception as exc:
            raise CheckpointError(
                f"cannot read {path} as a PyTorch checkpoint ({type(exc).__name__}: {_first_line(exc)}); "
                "is it a complete .pth file?") from None
        if not trust_pickle:
            _check_plain_data(obj, path)
        sd = _find_state_dict(obj, path)
    return _normalise(sd, path)


MAX_DEPTH = 64


def _check_plain_data(obj, path: Path, depth: int = 0) -> None:
    """Refuse numpy values whose dtype the pickle forged. The allowed dtype classes take any state: a file
    can make a "float64" that holds an object pointer while its flags say it holds none, and reading that
    array dereferences whatever the file wrote there (a segfault). A real dtype equals the one its own
    type string makes."""
    if depth > MAX_DEPTH:
        raise CheckpointError(f"{path} nests its data more than {MAX_DEPTH} levels deep; it is no training file.")
    if isinstance(obj, (np.ndarray, np.generic, np.dtype)):
        dt = obj if isinstance(obj, np.dtype) else obj.dtype
        plain = np.dtype(dt.str) if dt.fields is None and dt.kind != "V" else None
        if plain is None or dt.hasobject or dt != plain or dt.flags != plain.flags or dt.itemsize != plain.itemsize:
            raise CheckpointError(f"{path} holds a numpy value of a crafted dtype ({dt!r}); it is no training "
                                  "file's plain data. Load it with trust_pickle=True only if you made it.")
        return
    if isinstance(obj, dict):
        items = list(obj.keys()) + list(obj.values())
    elif isinstance(obj, (list, tuple, set, frozenset)):
        items = list(obj)
    elif isinstance(obj, argparse.Namespace):
        items = list(vars(obj).values())
    else:
        return
    for item in items:
        _check_plain_data(item, path, depth + 1)


def _find_state_dict(obj, path: Path) -> dict:
    if isinstance(obj, dict):
        for key in STATE_DICT_KEYS:
            if isinstance(obj.get(key), dict):
                return obj[key]
        if obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
            return obj
    if isinstance(obj, nn.Module):
        return obj.state_dict()
    raise CheckpointError(
        f"{path} holds no state dict: expected a dict with one of {STATE_DICT_KEYS} or a dict of tensors, "
        f"got {type(obj).__name__}" + (f" with keys {sorted(obj)[:8]}" if isinstance(obj, dict) else ""))


def _check_npz_headers(data, path: Path) -> None:
    """Each member's ``.npy`` header, read before its data: real numbers only (no objects, strings or complex
    values), at most ``MAX_ELEMENTS`` in all."""
    total = 0
    others = [n for n in data.zip.namelist() if not n.endswith(".npy")]
    if others:                          # numpy reads such a member raw, past any header check
        raise CheckpointError(f"{path} holds {others[0]!r}, which is no .npy member; it was not written by "
                              "numpy.savez or `sofi-edge convert`.")
    for key in data.files:
        if key == NPZ_ARCH_KEY:
            continue
        with data.zip.open(f"{key}.npy") as member:
            version = np.lib.format.read_magic(member)
            shape, _, dtype = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                               else np.lib.format.read_array_header_2_0)(member)
        if dtype.kind not in "fiub":
            raise CheckpointError(f"{path}: {key} is {dtype}, not real numbers; it is no checkpoint's tensor.")
        total += math.prod(shape)
        if total > MAX_ELEMENTS:
            raise CheckpointError(f"{path} declares more than {MAX_ELEMENTS} numbers (at {key}, {shape}); the "
                                  "models hold at most ~83 M: it is no checkpoint of theirs.")


MAX_TENSOR_BYTES = MAX_ELEMENTS * 8   # float64 at the element cap
STORED_SLACK = 1 << 20               # torch.save stores its records uncompressed; small ones may be deflated


def _check_torch_zip(path: Path) -> None:
    """The records of a zip-format ``.pth``, from its directory before torch reads them: at most
    ``MAX_TENSOR_BYTES`` in all, and none inflating beyond what it holds by more than ``STORED_SLACK``
    (torch writes them stored: a 9.4 MB file deflated to 2 GiB is crafted). The legacy format is no zip
    and costs what it holds on disk."""
    with open(path, "rb") as f:
        if f.read(4) != b"PK\x03\x04":           # how torch tells a zip checkpoint (not zipfile's end scan)
            return
    try:
        with zipfile.ZipFile(path) as archive:
            infos = archive.infolist()
            with open(path, "rb") as f:
                end = zipfile._EndRecData(f)     # the end record, where torch's reader (miniz) takes its offset
        # zipfile finds the central directory before the end record; miniz at the offset that record
        # states. Where they differ (a second directory planted before the end), each reads another one.
        if end is None or archive.start_dir != end[zipfile._ECD_OFFSET]:
            raise zipfile.BadZipFile("its central directory is not where its end record says")
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise CheckpointError(f"cannot read {path} as a PyTorch checkpoint ({exc}); is it a complete .pth file?") \
            from None
    total = sum(i.file_size for i in infos)
    if total > MAX_TENSOR_BYTES:
        raise CheckpointError(f"{path} holds {total} bytes once inflated, more than {MAX_TENSOR_BYTES}; the models "
                              "hold at most ~83 M numbers: it is no checkpoint of theirs.")
    for info in infos:
        if info.file_size > info.compress_size + STORED_SLACK:
            raise CheckpointError(f"{path}: its record {info.filename} inflates from {info.compress_size} to "
                                  f"{info.file_size} bytes; torch.save writes records uncompressed: the file is "
                                  "crafted.")


def _normalise(sd: dict, path: Path | str = "checkpoint") -> dict[str, torch.Tensor]:
    """Tensors only, prefixes stripped, floats as float32. Each must be a plain dense tensor of real numbers
    that owns its elements (an expanded view of one number is refused before it is copied), at most
    ``MAX_ELEMENTS`` in all, and every float finite."""
    out, total, bad = {}, 0, []
    for key, value in sd.items():
        if not isinstance(key, str):
            raise CheckpointError(f"{path}: its state dict has a key {key!r} that is no name; a checkpoint's keys "
                                  "are parameter names.")
        if not isinstance(value, torch.Tensor) or key.endswith(IGNORED_SUFFIXES):
            continue
        if value.layout != torch.strided or value.dtype not in DTYPES:
            raise CheckpointError(f"{path}: {key} is a {value.layout} {value.dtype} tensor; a checkpoint's are "
                                  "dense real numbers.")
        if value.device.type != "cpu":            # map_location="cpu" leaves a meta tensor where it is
            raise CheckpointError(f"{path}: {key} is a {value.device.type} tensor, which holds no values; a "
                                  "checkpoint's tensors hold their numbers.")
        held = value.untyped_storage().nbytes() - value.storage_offset() * value.element_size()
        if value.numel() * value.element_size() > held:
            raise CheckpointError(f"{path}: {key} {tuple(value.shape)} repeats {held} bytes of storage (an expanded "
                                  "view, e.g. of one number); a saved parameter holds its own values.")
        total += value.numel()
        if total > MAX_ELEMENTS:
            raise CheckpointError(f"{path} holds more than {MAX_ELEMENTS} numbers (at {key}); the models hold at "
                                  "most ~83 M: it is no checkpoint of theirs.")
        key = key.removeprefix("module.")
        if key in out:                            # the same parameter twice: which one is the model's?
            raise CheckpointError(f"{path} holds both {key} and module.{key}; it was not saved from one "
                                  "model (a DataParallel file has the prefix on every key).")
        out[key] = value.float() if value.is_floating_point() else value
        if value.is_floating_point() and not bool(torch.isfinite(out[key]).all()):
            bad.append(key)
    if bad:
        raise CheckpointError(f"{path}: {len(bad)} tensor(s) hold NaN or infinity ({_listing(bad, 6)}); the "
                              "checkpoint is damaged.")
    return out


def _fill_aliases(model: nn.Module, sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Complete keys that name one shared tensor (MSCC's two backbone prefixes) from whichever is present."""
    groups: dict[int, list[str]] = {}
    for key, tensor in model.state_dict(keep_vars=True).items():
        groups.setdefault(id(tensor), []).append(key)
    sd = dict(sd)
    for names in groups.values():
        present = [n for n in names if n in sd]
        if present and len(names) > 1:
            ref = sd[present[0]]
            for n in present[1:]:
                if sd[n].shape == ref.shape and not torch.equal(sd[n], ref):
                    raise CheckpointError(
                        f"keys {present[0]} and {n} are one shared parameter in the official model but "
                        "hold different values in this checkpoint; it was not saved from the official model.")
            for n in names:
                sd.setdefault(n, ref)
    return sd


def _listing(keys: list[str], limit: int = 12) -> str:
    # Printable: a key holding a newline made the error two lines, its second a forged "wrote ..." line.
    shown = ", ".join(printable(k) for k in keys[:limit])
    return shown + (f", … ({len(keys) - limit} more)" if len(keys) > limit else "")


def load_state_dict_into(model: nn.Module, sd: dict[str, torch.Tensor], source: str = "checkpoint") -> None:
    """Strict load: every key present, none extra, every shape right; else a CheckpointError that lists them."""
    arch = getattr(model, "arch", None)
    # A frozen batch norm drops the counter an nn.BatchNorm2d checkpoint carries, as the official loader does.
    frozen = {f"{name}.num_batches_tracked" for name, m in model.named_modules(remove_duplicate=False)  # MSCC's
              if isinstance(m, FrozenBatchNorm2d)}                                        # backbone: 2 prefixes
    sd = _fill_aliases(model, {k: v for k, v in sd.items() if k not in frozen})
    expected = model.state_dict()
    missing = [k for k in expected if k not in sd]
    unexpected = [k for k in sd if k not in expected]
    wrong = [f"{k} {tuple(sd[k].shape)} ≠ {tuple(v.shape)}" for k, v in expected.items()
             if k in sd and sd[k].shape != v.shape]
    # A float parameter from an integer or boolean tensor (or a counter from floats): the checkpoint was
    # not saved from the model, and export's verification would compare torch with ONNX on the same garbage.
    wrong += [f"{k} {sd[k].dtype} for {v.dtype}" for k, v in expected.items()
              if k in sd and sd[k].is_floating_point() != v.is_floating_point()]
    if missing or unexpected or wrong:
        looks = guess_arch(sd)
        want = ARCH_SPECS[arch].display if arch else type(model).__name__
        if looks and looks != arch:
            head = f"{source}: this checkpoint is {ARCH_SPECS[looks].display}, not {want}; use --arch {looks}."
        elif looks is None:
            names = [s.display for s in ARCH_SPECS.values()]
            head = (f"{source}: this checkpoint is not {', '.join(names[:-1])} or {names[-1]} "
                    "(its keys match none of them).")
        else:
            head = f"{source}: the checkpoint does not fit {want}."
        parts = [head]
        if missing:
            parts.append(f"missing {len(missing)} keys: {_listing(missing)}")
        if unexpected:
            parts.append(f"unexpected {len(unexpected)} keys: {_listing(unexpected)}")
        if wrong:
            parts.append(f"wrong shape or type for {len(wrong)} keys: {_listing(wrong)}")
        raise CheckpointError(parts[0] + " " + "; ".join(parts[1:]))
    model.load_state_dict(sd, strict=True)


def load_checkpoint(model: nn.Module, path: str | Path, trust_pickle: bool = False) -> nn.Module:
    """Load an official (or converted) checkpoint into ``model`` strictly; returns the model."""
    load_state_dict_into(model, read_state_dict(path, trust_pickle), source=str(path))
    return model


def load_state_dict_file(path: str | Path, trust_pickle: bool = False) -> dict[str, torch.Tensor]:
    """Public alias of ``read_state_dict``."""
    return read_state_dict(path, trust_pickle)


def convert_checkpoint(src: str | Path, dst: str | Path, trust_pickle: bool = False) -> Path:
    """Rewrite any accepted checkpoint as a pickle-free ``.npz`` of float32 arrays, written under a
    temporary name and renamed to ``dst`` when complete (a killed run leaves no partial file, a symlink
    at ``dst`` is replaced, not written through)."""
    dst = Path(dst)
    if dst.suffix != ".npz":
        raise CheckpointError(f"convert writes .npz files; got {dst}")
    check_output_path(dst, (src,), CheckpointError)
    sd = read_state_dict(src, trust_pickle)
    if NPZ_ARCH_KEY in sd:
        raise CheckpointError(f"{src} holds a tensor named {NPZ_ARCH_KEY}, the name convert gives the arch; it is "
                              "no checkpoint of the models.")
    arrays = {k: v.detach().cpu().numpy() for k, v in sd.items()}
    arch = guess_arch(sd)
    if arch:
        arrays[NPZ_ARCH_KEY] = np.array(arch)
    tmp = temporary_path(dst)
    try:
        with open(tmp, "xb") as fh:
            _write_npz(fh, arrays)
        os.replace(tmp, dst)
    except OSError as exc:
        raise CheckpointError(f"cannot write {dst}: {exc.strerror or exc}") from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
    return dst


MAX_MEMBER_NAME_BYTES = 0xFFFF       # a zip member's name length is 16 bits (70 000 chars raised struct.error)


def _write_npz(fh, arrays: dict[str, np.ndarray]) -> None:
    """``arrays`` as the ``.npy`` members of an uncompressed zip, as ``np.savez`` writes them, each key one
    member (``np.savez`` takes them as keywords, so a parameter named ``file`` clashed and one named
    ``allow_pickle`` vanished). A key that would not be one plain member name is refused: zipfile cuts a name
    at a NUL (a duplicate that overwrote another key), numpy reads a key ending in ``.npy`` as another one,
    and a path (``../x``) is a member some unzip tools write outside the folder."""
    for key in arrays:
        try:
            encoded = key.encode("utf-8")       # a name holding a lone surrogate raised UnicodeEncodeError
        except UnicodeEncodeError:
            encoded = b""
        if (not encoded or "\0" in key or "/" in key or "\\" in key or key.startswith(".")
                or key.endswith(".npy") or len(encoded) + 4 > MAX_MEMBER_NAME_BYTES):
            raise CheckpointError(f"the checkpoint's key '{printable(key[:200])}' cannot be a .npz member name; it "
                                  "is no parameter name of the models.")
    with zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as archive:
        for key, value in arrays.items():
            with archive.open(f"{key}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)
