"""The map store: numbered, validated bundle versions on disk, one of them active.

Layout under the store root::

    versions/000003/        an extracted, validated bundle (manifest.json + its files)
    versions/000003.json    what the store knows of it (source, sha256, size, upload time)
    state.json              {"active": 3, "history": [1, 3]}  (written atomically)
    incoming/               uploads and extractions in progress (never read as maps)

A version enters ``versions/`` only after the full check of :func:`sbev.bundle.load_bundle` and a
probe inference; until then it lives in ``incoming/``, so a bad upload changes nothing. Activation
swaps one reference: a request holds the :class:`MapRuntime` it started with to the end.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sbev.bev import BevSpec
from sbev.bundle import Bundle, BundleError, load_bundle, sha256_file
from sbev.errors import SbevError
from sbev.io import atomic_write_json
from sbev.localizer import Localizer, LocalizerOptions
from sbev.stereo import StereoConfig
from service.errors import Conflict, Invalid, NotFound
from service.track_pool import MapRecipe


@dataclass(frozen=True)
class MapRuntime:
    """One loaded map version: everything a frame needs, read-only and shared by threads."""

    version: int
    bundle: Bundle
    localizer: Localizer
    segmenter: object | None  # an OnnxSegmenter, or None for a map built on label images
    stereo: StereoConfig
    node_average: np.ndarray | None
    options: LocalizerOptions = LocalizerOptions()  # the store's, for every version alike

    def recipe(self) -> MapRecipe:
        """What a tracking worker process needs to open this version the same way."""
        return MapRecipe(self.bundle.root, self.version, self.options)

    @property
    def map_id(self) -> str:
        return self.bundle.manifest.map_id

    @property
    def spec(self) -> BevSpec:
        return self.bundle.manifest.bev_spec

    @property
    def num_classes(self) -> int:
        return len(self.bundle.manifest.class_names)


def open_runtime(version: int, bundle: Bundle, options: LocalizerOptions = LocalizerOptions()) -> MapRuntime:
    """Start the models and index and run one probe inference through all of them."""
    localizer = Localizer(bundle, intra_op_threads=1, options=options)
    segmenter = bundle.segmenter(intra_op_threads=1)
    n = localizer.spec.size_px
    try:
        localizer.localize(np.ones((n, n), np.uint8))  # filled: a blank S-BEV is refused before inference
        if segmenter is not None:
            segmenter.segment(np.zeros((48, 64, 3), np.uint8))
        stereo = bundle.manifest.stereo_config("query")  # the frames it is sent are queries
    except (SbevError, ValueError) as exc:
        raise BundleError(f"{bundle.source}: probe inference failed ({exc})") from None
    return MapRuntime(version, bundle, localizer, segmenter, stereo, bundle.node_average(), options)


class MapStore:
    """Thread-safe; mutations are serialised by one lock, reads of the active map take none."""

    def __init__(self, root: Path, options: LocalizerOptions = LocalizerOptions()):
        self.root = Path(root)
        self.options = options  # how every version is served (its fine_pose None: each map's own)
        (self.root / "versions").mkdir(parents=True, exist_ok=True)
        (self.root / "incoming").mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self._active: MapRuntime | None = None
        self._clean_incoming()
        state = self._state()
        if state["active"] is not None and self._dir(state["active"]).is_dir():
            self._active = self._open(state["active"])

    # -- reading ---------------------------------------------------------------------------
    @property
    def active(self) -> MapRuntime | None:
        return self._active

    def versions(self) -> list[dict]:
        state = self._state()
        out = []
        for meta_path in sorted((self.root / "versions").glob("*.json")):
            meta = json.loads(meta_path.read_text())
            meta["active"] = meta["version"] == state["active"]
            out.append(meta)
        return out

    # -- adding ----------------------------------------------------------------------------
    def add_file(self, archive: Path, source: str) -> dict:
        """Validate an archive (or directory) and keep it as the next version; returns its record."""
        archive = Path(archive)
        with tempfile.TemporaryDirectory(dir=self.root / "incoming", prefix="check-") as tmp:
            if archive.is_dir():
                staged = Path(tmp) / "bundle"
                shutil.copytree(archive, staged)
                bundle = load_bundle(staged)
            else:  # extracted into tmp and validated there, once
                bundle = load_bundle(archive, workdir=Path(tmp))
                staged = bundle.root
            open_runtime(0, bundle, self.options)  # probe: refuse a map that cannot answer a frame
            digest = sha256_file(archive) if archive.is_file() else None
            with self._lock:
                version = self._next_version()
                final = self._dir(version)
                staged.rename(final)
                record = {
                    "version": version,
                    "map_id": bundle.manifest.map_id,
                    "bundle_map_version": bundle.manifest.map_version,
                    "nodes": len(bundle.manifest.nodes),
                    "source": source,
                    "sha256": digest,
                    "added_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                }
                atomic_write_json(self._meta(version), record)
        return record

    def incoming_file(self):
        """A temporary file in ``incoming/`` for an upload in progress (removed on close)."""
        return tempfile.NamedTemporaryFile(dir=self.root / "incoming", prefix="upload-", suffix=".tar.gz")

    def import_if_new(self, path: Path) -> int:
        """The version holding this exact archive, added first if the store lacks it."""
        path = Path(path)
        digest = sha256_file(path) if path.is_file() else None
        for rec in self.versions():
            if digest is not None and rec.get("sha256") == digest:
                return rec["version"]
        return self.add_file(path, str(path))["version"]

    # -- switching -------------------------------------------------------------------------
    def activate(self, version: int) -> MapRuntime:
        with self._lock:
            if not self._dir(version).is_dir():
                raise NotFound(f"map version {version} does not exist")
            runtime = self._open(version)
            state = self._state()
            history = [v for v in state["history"] if v != version] + [version]
            self._write_state(version, history)
            self._active = runtime  # one reference swap: requests in flight keep the old one
            return runtime

    def rollback(self) -> MapRuntime:
        """Back to the version active before the current one."""
        with self._lock:
            state = self._state()
            history = [v for v in state["history"] if self._dir(v).is_dir()]
            if len(history) < 2:
                raise Conflict("no earlier map version to roll back to")
            previous = history[-2]
            runtime = self._open(previous)
            self._write_state(previous, history[:-1])
            self._active = runtime
            return runtime

    def delete(self, version: int) -> None:
        with self._lock:
            if not self._dir(version).is_dir():
                raise NotFound(f"map version {version} does not exist")
            state = self._state()
            if state["active"] == version:
                raise Conflict(f"map version {version} is active; activate another one first")
            self._meta(version).unlink(missing_ok=True)
            trash = self.root / "incoming" / f"delete-{version:06d}-{time.time_ns()}"
            self._dir(version).rename(trash)  # gone from versions/ at once, removed after
            shutil.rmtree(trash, ignore_errors=True)
            self._write_state(state["active"], [v for v in state["history"] if v != version])

    # -- internals -------------------------------------------------------------------------
    def _dir(self, version: int) -> Path:
        return self.root / "versions" / f"{int(version):06d}"

    def _meta(self, version: int) -> Path:
        return self.root / "versions" / f"{int(version):06d}.json"

    def _open(self, version: int) -> MapRuntime:
        try:
            return open_runtime(version, load_bundle(self._dir(version)), self.options)
        except BundleError as exc:
            raise Invalid(f"map version {version}: {exc}") from None

    def _next_version(self) -> int:
        taken = [int(p.name) for p in (self.root / "versions").iterdir() if p.is_dir() and p.name.isdigit()]
        return max(taken, default=0) + 1

    def _state(self) -> dict:
        path = self.root / "state.json"
        if not path.is_file():
            return {"active": None, "history": []}
        return json.loads(path.read_text())

    def _write_state(self, active: int | None, history: list[int]) -> None:
        atomic_write_json(self.root / "state.json", {"active": active, "history": history})

    def _clean_incoming(self) -> None:
        for p in (self.root / "incoming").iterdir():  # left by a crash mid-upload
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
