"""Build the native libraries with g++ (and nvcc for CUDA sources), cached.

``python -m custom_ops.build`` builds every library that has sources:
``msda`` (the onnxruntime MSDeformAttn custom op; with its CUDA kernel where
nvcc and a CUDA-enabled onnxruntime are present) and ``lsd`` (plain C++ from
``custom_ops/lsd/*.cc``, if that folder has sources) and ``msda_openvino``
(the same op as an OpenVINO extension, built against the installed openvino
wheel's SDK; skipped with a message when openvino is not installed).

A library is rebuilt only when its build key changes: the contents of its
sources and of the headers beside them, the onnxruntime headers, the
compiler's version and the flags.
"""
from __future__ import annotations

import argparse
import fcntl
import hashlib
import importlib.util
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from custom_ops.paths import BUILD_COMMAND, PACKAGE_DIR, SANITIZE_ENV, build_dir, library_file, sanitize_mode
from custom_ops.errors import CustomOpBuildError
from custom_ops.msda.constants import DOMAIN as MSDA_DOMAIN, OP as MSDA_OP

# No -march=native: the library must run on any x86-64 it is copied to; hot
# loops pick their instruction set at load time (target_clones) instead.
BASE_FLAGS: tuple[str, ...] = ("-O3", "-shared", "-fPIC", "-std=c++17", "-Wall")
# Sanitizer build (python -m custom_ops.build --sanitize): AddressSanitizer for out-of-bounds
# and use-after-free, UBSan for overflow, misalignment and the like; any UBSan report aborts.
SANITIZE_FLAGS: tuple[str, ...] = ("-O1", "-g", "-fno-omit-frame-pointer", "-fsanitize=address,undefined",
                                   "-fno-sanitize-recover=undefined")
# Real SASS for common datacenter/desktop GPUs plus PTX for newer ones.
CUDA_GENCODE: tuple[str, ...] = (
    "-gencode=arch=compute_75,code=[sm_75,compute_75]",
    "-gencode=arch=compute_80,code=sm_80",
    "-gencode=arch=compute_86,code=sm_86",
    "-gencode=arch=compute_90,code=sm_90",
)
CUDA_ENV: str = "SOFI_EDGE_CUDA"
MSDA_DIR: Path = PACKAGE_DIR / "msda"
LSD_DIR: Path = PACKAGE_DIR / "lsd"
_LOCAL_HEADER_SUFFIXES: tuple[str, ...] = (".h", ".hpp", ".cuh", ".inc")


def _tool_version(tool: str) -> str:
    proc = subprocess.run([tool, "--version"], capture_output=True, text=True)
    return proc.stdout.strip()


def _compiler() -> str:
    cxx = os.environ.get("CXX", "g++")
    if shutil.which(cxx) is None:
        raise CustomOpBuildError(
            f"C++ compiler `{cxx}` not found; install g++ (Debian: apt-get install g++) "
            f"or set CXX to a C++17 compiler")
    return cxx


def nvcc_path() -> str | None:
    """nvcc on PATH, else under ``$CUDA_HOME`` or /usr/local/cuda."""
    found = shutil.which("nvcc")
    if found:
        return found
    for home in (os.environ.get("CUDA_HOME"), os.environ.get("CUDA_PATH"), "/usr/local/cuda"):
        if home and (Path(home) / "bin" / "nvcc").is_file():
            return str(Path(home) / "bin" / "nvcc")
    return None


def _cudart_dir(nvcc: str) -> Path:
    """Folder of libcudart.so for ``nvcc`` (which may be a wrapper script)."""
    homes = [os.environ.get("CUDA_HOME"), os.environ.get("CUDA_PATH"), str(Path(os.path.realpath(nvcc)).parent.parent)]
    dry = subprocess.run([nvcc, "--dryrun", "-x", "cu", os.devnull], capture_output=True, text=True)
    homes += [line.split("=", 1)[1] for line in (dry.stdout + dry.stderr).splitlines() if line.startswith("#$ TOP=")]
    homes.append("/usr/local/cuda")
    for home in filter(None, homes):
        for lib in ("lib64", "targets/x86_64-linux/lib", "lib"):
            if (Path(home) / lib / "libcudart.so").exists():
                return (Path(home) / lib).resolve()
    raise CustomOpBuildError(f"libcudart.so not found next to {nvcc}; set CUDA_HOME to the CUDA toolkit folder")


def _build_key(name: str, sources: Sequence[Path], cuda_sources: Sequence[Path], include_dirs: Sequence[Path],
               command_parts: Sequence[str], tools: Sequence[str]) -> str:
    digest = hashlib.sha256(name.encode())
    files = list(sources) + list(cuda_sources)
    local_headers = sorted({h for s in files for h in s.parent.iterdir() if h.suffix in _LOCAL_HEADER_SUFFIXES})
    for path in files + local_headers:
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    for folder in include_dirs:  # the onnxruntime headers define the ABI version
        for header in sorted(folder.glob("onnxruntime_*.h")):
            digest.update(header.name.encode() + b"\0" + header.read_bytes())
    for part in [*command_parts, *(_tool_version(t) for t in tools)]:
        digest.update(part.encode() + b"\0")
    return digest.hexdigest()


@contextmanager
def _locked(folder: Path) -> Iterator[None]:
    """Serialise builds into one folder across processes (parallel test runs).

    The lock file lives in the temp folder so that the output folder holds
    nothing but libraries (it is shipped as package data).
    """
    folder.mkdir(parents=True, exist_ok=True)
    tag = hashlib.sha256(str(folder.resolve()).encode()).hexdigest()[:16]
    with open(Path(tempfile.gettempdir()) / f"sofi-edge-build-{tag}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _run_compiler(cmd: list[str], what: str) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise CustomOpBuildError(
            f"building {what} failed (exit {proc.returncode}):\n  {' '.join(cmd)}\n"
            f"{(proc.stderr or proc.stdout).strip()[-4000:]}\n"
            f"Fix the compile error above, or check the compiler and headers, then rerun `{BUILD_COMMAND}`")


def build_library(name: str, sources: list[Path], *, ort_headers: bool, extra_flags: Sequence[str] = (),
                  out_dir: Path | None = None, cuda_sources: Sequence[Path] = (),
                  cuda_flags: Sequence[str] = (), include_dirs_extra: Sequence[Path] = (),
                  link_extra: Sequence[str] = ()) -> Path:
    """Compile ``sources`` into ``libsofi_edge_<name>.so`` and return its path.

    ``ort_headers`` adds onnxruntime's header folder (fetched if needed) to the
    include path; ``cuda_sources`` are compiled by nvcc and linked with cudart.
    The folder of each source is on the include path too. The result goes to
    ``out_dir`` (default :func:`custom_ops.paths.build_dir`) and is reused
    while the build key is unchanged. ``include_dirs_extra`` and ``link_extra``
    (linker arguments) add another SDK, e.g. OpenVINO's. In sanitize mode
    (``$SOFI_EDGE_SANITIZE``) ``SANITIZE_FLAGS`` are added. Raises ``CustomOpBuildError``.
    """
    sources = [Path(s).resolve() for s in sources]
    cuda_sources = [Path(s).resolve() for s in cuda_sources]
    if not sources:
        raise CustomOpBuildError(f"no sources given for library `{name}`; pass the .cc files to compile")
    missing = [str(s) for s in sources + cuda_sources if not s.is_file()]
    if missing:
        raise CustomOpBuildError(f"sources of library `{name}` not found: {', '.join(missing)}")
    cxx = _compiler()
    include_dirs = sorted({s.parent for s in sources + cuda_sources})
    if ort_headers:
        from custom_ops.headers import ort_include_dir  # only builds that need them fetch headers
        include_dirs.append(ort_include_dir())
    include_dirs += [Path(d) for d in include_dirs_extra]
    includes = [f"-I{d}" for d in include_dirs]
    flags = [*BASE_FLAGS, *extra_flags, *(SANITIZE_FLAGS if sanitize_mode() else ())]
    tools = [cxx]
    nvcc = None
    link: list[str] = list(link_extra)
    if cuda_sources:
        nvcc = nvcc_path()
        if nvcc is None:
            raise CustomOpBuildError(f"library `{name}` has CUDA sources but nvcc was not found; "
                                     f"put nvcc on PATH or set CUDA_HOME")
        tools.append(nvcc)
        libdir = _cudart_dir(nvcc)
        link += [f"-L{libdir}", "-lcudart", f"-Wl,-rpath,{libdir}"]
    key = _build_key(name, sources, cuda_sources, include_dirs, [*flags, *cuda_flags, *link], tools)

    out_dir = Path(out_dir) if out_dir else build_dir()
    target = library_file(name, out_dir)
    stamp = target.with_name(target.name + ".key")
    with _locked(out_dir):
        if target.is_file() and stamp.is_file() and stamp.read_text().strip() == key:
            return target
        with tempfile.TemporaryDirectory(prefix=f".{name}-", dir=out_dir) as tmp_name:
            tmp = Path(tmp_name)
            objects = []
            for i, cu in enumerate(cuda_sources):
                obj = tmp / f"{i}_{cu.stem}.o"
                _run_compiler([nvcc, "-c", "-O3", "-std=c++17", "-Xcompiler", "-fPIC", *CUDA_GENCODE,
                               *cuda_flags, *includes, str(cu), "-o", str(obj)], f"{cu.name} for `{name}`")
                objects.append(str(obj))
            built = tmp / target.name
            _run_compiler([cxx, *flags, *includes, *map(str, sources), *objects, "-o", str(built), *link],
                          f"library `{name}`")
            # A fresh inode: processes that mapped the old file keep a valid copy.
            os.replace(built, target)
        stamp.write_text(key + "\n")
    return target


def cuda_wanted() -> bool:
    """Whether to build CUDA kernels: ``$SOFI_EDGE_CUDA`` (1/0) or nvcc + CUDA onnxruntime."""
    forced = os.environ.get(CUDA_ENV, "").strip().lower()
    if forced in ("1", "on", "yes", "true"):
        return True
    if forced in ("0", "off", "no", "false"):
        return False
    if nvcc_path() is None or importlib.util.find_spec("onnxruntime") is None:
        return False
    try:
        import onnxruntime
    except ImportError:
        return False
    return "CUDAExecutionProvider" in onnxruntime.get_available_providers()


def build_msda(out_dir: Path | None = None, cuda: bool | None = None) -> Path:
    """Build the MSDeformAttn custom-op library (CPU; plus CUDA when ``cuda``)."""
    cuda = (cuda_wanted() and not sanitize_mode()) if cuda is None else cuda
    flags = [f'-DSOFI_EDGE_DOMAIN="{MSDA_DOMAIN}"', f'-DSOFI_EDGE_MSDA_OP="{MSDA_OP}"',
             "-fvisibility=hidden", "-ffp-contract=fast"]  # -std=c++17 alone would forbid FMA contraction
    if cuda:
        flags.append("-DSOFI_EDGE_WITH_CUDA")
    return build_library("msda", [MSDA_DIR / "register.cc", MSDA_DIR / "kernel_cpu.cc"], ort_headers=True,
                         extra_flags=flags, out_dir=out_dir,
                         cuda_sources=[MSDA_DIR / "kernel_cuda.cu"] if cuda else ())


OPENVINO_LIB: str = "msda_openvino"
OPENVINO_EXTRA: str = "pip install 'sofi-edge[openvino]'"


class OpenVINONotInstalled(CustomOpBuildError):
    """The OpenVINO extension was asked for but the openvino package is not installed."""


def openvino_sdk() -> tuple[str, Path, Path]:
    """(version, include folder, library folder) of the installed openvino wheel, found without importing it."""
    try:
        spec = importlib.util.find_spec("openvino")
    except ValueError:                 # sys.modules["openvino"] is None: import blocked
        spec = None
    if spec is None or not spec.submodule_search_locations:
        raise OpenVINONotInstalled(f"openvino is not installed, so its MSDeformAttn extension is not built; "
                                   f"install it with `{OPENVINO_EXTRA}` and rerun `python -m custom_ops.build`")
    root = Path(next(iter(spec.submodule_search_locations)))
    include, libs = root / "include", root / "libs"
    if not (include / "openvino" / "op" / "op.hpp").is_file() or not libs.is_dir():
        raise CustomOpBuildError(f"the openvino package at {root} has no C++ SDK (openvino/include, openvino/libs); "
                                 f"reinstall the wheel with `{OPENVINO_EXTRA}`")
    from importlib import metadata

    try:
        version = metadata.version("openvino")
    except metadata.PackageNotFoundError:
        version = "unknown"
    return version, include, libs


def _versioned_lib(libs: Path, stem: str) -> Path:
    """``libs/<stem>.so`` or its one versioned file (the wheel ships only e.g. libopenvino.so.2650)."""
    found = sorted(p for p in libs.glob(f"{stem}.so*") if p.name == f"{stem}.so" or p.name[len(stem) + 4:].isdigit())
    if not found:
        raise CustomOpBuildError(f"{stem}.so not found in {libs}; reinstall openvino with `{OPENVINO_EXTRA}`")
    return found[0]


def build_msda_openvino(out_dir: Path | None = None) -> Path:
    """Build the OpenVINO extension of MSDeformAttn against the installed openvino wheel.

    Raises ``OpenVINONotInstalled`` (a ``CustomOpBuildError``) when openvino is absent.
    """
    version, include, libs = openvino_sdk()
    link = [str(_versioned_lib(libs, "libopenvino")), str(_versioned_lib(libs, "libtbb")), f"-Wl,-rpath,{libs}"]
    flags = [f'-DSOFI_EDGE_DOMAIN="{MSDA_DOMAIN}"', f'-DSOFI_EDGE_MSDA_OP="{MSDA_OP}"',
             f'-DSOFI_EDGE_OPENVINO_VERSION="{version}"',     # in the build key: a new wheel rebuilds
             "-fvisibility=hidden", "-ffp-contract=fast", "-Wno-deprecated-declarations"]
    return build_library(OPENVINO_LIB, [MSDA_DIR / "openvino_ext.cc", MSDA_DIR / "kernel_cpu.cc"],
                         ort_headers=False, extra_flags=flags, out_dir=out_dir, include_dirs_extra=[include],
                         link_extra=link)


def build_lsd(out_dir: Path | None = None) -> Path:
    """Build the plain C++ LSD library from ``custom_ops/lsd/*.cc``."""
    return build_library("lsd", sorted(LSD_DIR.glob("*.cc")), ort_headers=False, out_dir=out_dir)


def available_libraries() -> list[str]:
    """Names of the libraries whose sources are present."""
    names = ["msda", OPENVINO_LIB]
    if LSD_DIR.is_dir() and any(LSD_DIR.glob("*.cc")):
        names.append("lsd")
    return names


def build_all(out_dir: Path | None = None, cuda: bool | None = None,
              names: Sequence[str] | None = None) -> dict[str, Path]:
    """Build every library that has sources (or those in ``names``); returns name -> path.

    Each library is attempted even if another fails; failures are then raised
    together as one ``CustomOpBuildError``.
    """
    builders = {"msda": lambda: build_msda(out_dir, cuda), "lsd": lambda: build_lsd(out_dir),
                OPENVINO_LIB: lambda: build_msda_openvino(out_dir)}
    present = available_libraries()
    unknown = [n for n in (names or ()) if n not in present]
    if unknown:
        raise CustomOpBuildError(f"no sources for library {', '.join(unknown)}; choose from {', '.join(present)}")
    jobs = {n: builders[n] for n in (names or present)}
    built, failed = {}, []
    for name, job in jobs.items():
        try:
            built[name] = job()
        except OpenVINONotInstalled as exc:
            if names:                      # asked for by name: not having openvino is an error
                failed.append(f"[{name}] {exc}")
            else:                          # an optional extra: say why it is skipped, build the rest
                print(f"skipped {name}: {exc}", file=sys.stderr)
        except CustomOpBuildError as exc:
            failed.append(f"[{name}] {exc}")
    if failed:
        done = ", ".join(f"{n}: {p}" for n, p in built.items()) or "none"
        raise CustomOpBuildError("\n".join(failed) + f"\n(built: {done})")
    return built


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=BUILD_COMMAND, description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help=f"libraries to build (default: all of {', '.join(available_libraries())})")
    parser.add_argument("--cuda", choices=("auto", "on", "off"), default="auto",
                        help="build the CUDA kernels (auto: where nvcc and a CUDA onnxruntime are present)")
    parser.add_argument("--out-dir", type=Path, default=None, help=f"output folder (default {build_dir()})")
    parser.add_argument("--sanitize", action="store_true",
                        help=f"ASan + UBSan build into its own folder (what ${SANITIZE_ENV}=1 selects; "
                             "run it with tests/sanitize/run.sh); CPU kernels only")
    args = parser.parse_args(argv)
    cuda = {"auto": None, "on": True, "off": False}[args.cuda]
    if args.sanitize:
        os.environ[SANITIZE_ENV] = "1"
        cuda = False            # nvcc objects are not instrumented; the CUDA launch shares validate.h
    try:
        built = build_all(args.out_dir, cuda, args.names or None)
    except CustomOpBuildError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for name, path in built.items():
        print(f"{name}: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
