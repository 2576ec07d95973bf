"""Our own sensor files beside a drive: GNSS fixes and INS velocities, one row per frame.

``gnss.txt`` (fixes in the map frame; a dropout is a missing row)::

    # frame timestamp_s x_m y_m sigma_m
    0 0.000000 12.3100 -4.0200 2.5000

``ins.txt`` (vehicle-frame velocities; a frame's row carries the vehicle to the next frame, as
dead reckoning and the filter integrate it)::

    # frame timestamp_s speed_mps yaw_rate_radps
    0 0.000000 8.3120 0.0104

``times.txt`` (KITTI's format): one timestamp in seconds per frame, frame 0 first.
Frames increase strictly; timestamps never go backwards.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sbev.errors import DatasetError

GNSS_HEADER = "# frame timestamp_s x_m y_m sigma_m"
INS_HEADER = "# frame timestamp_s speed_mps yaw_rate_radps"


@dataclass(frozen=True)
class GnssFixes:
    frame: np.ndarray  # (K,) int
    timestamp_s: np.ndarray
    xy_m: np.ndarray  # (K, 2) map frame
    sigma_m: np.ndarray


@dataclass(frozen=True)
class InsVelocities:
    frame: np.ndarray
    timestamp_s: np.ndarray
    speed_mps: np.ndarray
    yaw_rate_radps: np.ndarray


def read_table(path: Path, columns: int, header: str | None = None) -> tuple[np.ndarray, list[int]]:
    """Rows of a whitespace table with ``#`` comments -> (K, columns) float64 and line numbers."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError("file not found", path)
    rows, lines = [], []
    with path.open() as fh:
        for lineno, line in enumerate(fh, start=1):
            text = line.split("#", 1)[0].strip()
            if not text:
                continue
            parts = text.split()
            if len(parts) != columns:
                what = f" ({header.lstrip('# ')})" if header else ""
                raise DatasetError(f"expected {columns} columns{what}, found {len(parts)}", path, lineno)
            try:
                vals = [float(p) for p in parts]
            except ValueError as exc:
                raise DatasetError(f"not a number: {exc}", path, lineno) from None
            if not all(np.isfinite(vals)):
                raise DatasetError("NaN or infinite value", path, lineno)
            rows.append(vals)
            lines.append(lineno)
    return np.array(rows, dtype=np.float64).reshape(-1, columns), lines


def _check_order(path: Path, data: np.ndarray, lines: list[int]) -> None:
    for k in range(1, len(data)):
        if data[k, 0] <= data[k - 1, 0]:
            raise DatasetError(f"frame {int(data[k, 0])} does not follow frame {int(data[k - 1, 0])}", path, lines[k])
        if data[k, 1] < data[k - 1, 1]:
            raise DatasetError("timestamp goes backwards", path, lines[k])


def read_gnss(path: Path) -> GnssFixes:
    data, lines = read_table(path, 5, GNSS_HEADER)
    _check_order(path, data, lines)
    bad = np.nonzero(data[:, 4] <= 0)[0]
    if len(bad):
        raise DatasetError("sigma_m must be positive", path, lines[bad[0]])
    return GnssFixes(data[:, 0].astype(np.int64), data[:, 1], data[:, 2:4].copy(), data[:, 4].copy())


def read_ins(path: Path) -> InsVelocities:
    data, lines = read_table(path, 4, INS_HEADER)
    _check_order(path, data, lines)
    return InsVelocities(data[:, 0].astype(np.int64), data[:, 1], data[:, 2].copy(), data[:, 3].copy())


def read_times(path: Path) -> np.ndarray:
    data, lines = read_table(path, 1)
    t = data[:, 0]
    back = np.nonzero(np.diff(t) < 0)[0]
    if len(back):
        raise DatasetError("timestamp goes backwards", path, lines[back[0] + 1])
    return t


def format_gnss(fixes: GnssFixes) -> str:
    rows = [GNSS_HEADER]
    for f, t, (x, y), s in zip(fixes.frame, fixes.timestamp_s, fixes.xy_m, fixes.sigma_m, strict=True):
        rows.append(f"{int(f)} {t:.6f} {x:.4f} {y:.4f} {s:.4f}")
    return "\n".join(rows) + "\n"


def format_ins(ins: InsVelocities) -> str:
    rows = [INS_HEADER]
    for f, t, v, w in zip(ins.frame, ins.timestamp_s, ins.speed_mps, ins.yaw_rate_radps, strict=True):
        rows.append(f"{int(f)} {t:.6f} {v:.6f} {w:.6f}")
    return "\n".join(rows) + "\n"


def format_times(timestamps_s: np.ndarray) -> str:
    return "".join(f"{t:.6e}\n" for t in timestamps_s)
