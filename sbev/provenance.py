"""What software made an artifact: the versions of the packages whose arithmetic decides its
numbers, and the commit of the checkout it ran from.

Saved in every simulated drive's ``sim.json``, every map bundle's manifest (``training``) and
every ``sbev eval`` report (``config``). The KITTI 00 suite's map and drives, rebuilt on a fresh
machine under the same cache keys, read fog's node accuracy 98.2 % where the ones cached from an
earlier machine read 98.6 %; built twice on one machine they were identical. A reader comparing
two reports needs to see which case it is.
"""

from __future__ import annotations

import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path

import sbev

# distribution names per package, first installed wins (OpenCV ships under four names)
_DISTRIBUTIONS: dict[str, tuple[str, ...]] = {
    "numpy": ("numpy",),
    "scipy": ("scipy",),
    "opencv": (
        "opencv-contrib-python-headless",
        "opencv-contrib-python",
        "opencv-python-headless",
        "opencv-python",
    ),
    "onnxruntime": ("onnxruntime",),
    "faiss": ("faiss-cpu", "faiss"),
    "torch": ("torch",),
    "scikit-image": ("scikit-image",),
    "filterpy": ("filterpy",),
}
NOT_INSTALLED = "not installed"


def package_version(name: str) -> str:
    """The installed version of one of ``_DISTRIBUTIONS``' packages (``NOT_INSTALLED`` if none is)."""
    for dist in _DISTRIBUTIONS[name]:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return NOT_INSTALLED


def _git(root: Path, *args: str) -> str:
    return subprocess.run(
        ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10, check=True
    ).stdout.strip()


def git_commit(root: Path | None = None) -> str | None:
    """HEAD of the git checkout holding ``root`` (default: this package), with ``-dirty`` when
    tracked files differ from it; None outside a checkout or without git (an installed wheel,
    a container)."""
    root = Path(root or Path(sbev.__file__).resolve().parent)
    try:
        head = _git(root, "rev-parse", "HEAD")
        dirty = _git(root, "status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{head}-dirty" if dirty else head or None


# the vector extensions whose presence picks the kernels numpy, OpenCV, onnxruntime and torch run
_SIMD_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_vnni", "amx_tile")


def cpu(cpuinfo: Path = Path("/proc/cpuinfo")) -> dict[str, str | list[str]]:
    """The CPU's model name and which of ``_SIMD_FLAGS`` it has (from Linux's /proc/cpuinfo;
    elsewhere ``platform.processor()`` and no flags). Timings are the CPU's; so, by the kernels
    it picks, are some float results."""
    model, flags = "", set()
    try:
        for line in cpuinfo.read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key == "model name" and not model:
                model = value.strip()
            elif key == "flags" and not flags:
                flags = set(value.split())
    except OSError:
        pass
    return {"model": model or platform.processor() or "unknown", "simd": [f for f in _SIMD_FLAGS if f in flags]}


def software() -> dict[str, str | int | None | dict]:
    """sbev's version and commit, python, the machine's architecture, CPU count and CPU, and the
    versions of the numerical packages."""
    return {
        "sbev": sbev.__version__,
        "commit": git_commit(),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "cpu": cpu(),
        **{name: package_version(name) for name in _DISTRIBUTIONS},
    }
