"""The one exception root of the core library and its failure kinds.

Edges (CLI, HTTP, gRPC) translate these; nothing inside catches them to print.
"""

from __future__ import annotations

from pathlib import Path


def validation_message(exc, default: str = "input") -> str:
    """``where: what`` of a pydantic ValidationError's first error (its location dotted, or
    ``default`` where it has none), for the one-line messages the edges print."""
    first = exc.errors()[0]
    where = ".".join(map(str, first["loc"])) or default
    return f"{where}: {first['msg']}"


class SbevError(Exception):
    """Root of every error the core library raises on purpose."""


class ConfigError(SbevError):
    """A configuration value is missing, of the wrong kind or out of range."""


class GeometryError(SbevError):
    """Pose arrays of the wrong shape or with non-finite values."""


class CameraError(SbevError):
    """A camera or stereo rig description that cannot be used."""


class StereoError(SbevError):
    """Stereo images that cannot be matched (size, type, rig mismatch)."""


class SegmentationError(SbevError):
    """A segmenter that cannot run or label images it was given."""


class BevError(SbevError):
    """Inputs to the S-BEV projection that do not fit together."""


class TopoError(SbevError):
    """A trajectory that cannot make a topological map."""


class DatasetError(SbevError):
    """Malformed drive on disk; names the file and, where known, the line."""

    def __init__(self, message: str, path: Path | str | None = None, line: int | None = None):
        self.path = Path(path) if path is not None else None
        self.line = line
        where = ""
        if self.path is not None:
            where = f"{self.path}:{line}: " if line is not None else f"{self.path}: "
        super().__init__(f"{where}{message}")
