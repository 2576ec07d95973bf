"""Atomic file writes (write beside the target, then rename over it) and JSON settings reads."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

from sbev.errors import ConfigError, SbevError


def _umask() -> int:
    mask = os.umask(0)  # the only way to read it; at import, before any thread could race us
    os.umask(mask)
    return mask


# mkstemp makes 0600 files; a written result gets the mode a plain open() would give it
_FILE_MODE = 0o666 & ~_umask()


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_write_json(path: Path, obj: object) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def png_bytes(image: np.ndarray, rgb: bool = False) -> bytes:
    """PNG of a uint8/uint16 array; ``rgb`` images are converted to OpenCV's BGR first."""
    arr = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR) if rgb else image
    ok, buf = cv2.imencode(".png", arr)
    if not ok:
        raise SbevError(f"cannot encode a PNG of a {image.shape} {image.dtype} array")
    return buf.tobytes()


def write_png(path: Path, image: np.ndarray, rgb: bool = False) -> None:
    atomic_write_bytes(path, png_bytes(image, rgb))


def read_json_object(path: Path, what: str, error: type[SbevError] = ConfigError) -> dict:
    """The JSON object in ``path`` (a file of settings: ``what`` names it in the messages);
    a missing file, bad JSON or anything but an object raises ``error`` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: {what} not found")
    try:
        raw = json.loads(path.read_text())
    except (OSError, ValueError) as exc:  # UnicodeDecodeError is a ValueError
        raise error(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(raw, dict):
        raise error(f"{path}: {what} must be a JSON object")
    return raw
