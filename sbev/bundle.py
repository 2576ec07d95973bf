"""Map bundles: a directory or ``.tar.gz`` holding ``manifest.json`` and the files it names.

The manifest carries the format version, map id and version, the S-BEV spec and class table, the
topological nodes, the FAISS row -> node mapping, model inputs and outputs, the measurement
covariance, the training config and timings, and a sha256 for every file. :func:`load_bundle`
checks all of it and refuses anything that does not match, saying what and where; nothing is
half-loaded. No pickle anywhere: arrays are ``.npy`` read with ``allow_pickle=False``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tarfile
import tempfile
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from sbev.bev import BevSpec
from sbev.errors import SbevError, validation_message
from sbev.register import FinePoseConfig
from sbev.stereo import StereoConfig

FORMAT_VERSION = 1
MAX_MEMBERS = 64
MAX_MEMBER_BYTES = 2 << 30


Side = Literal["map", "query"]  # whose frames an S-BEV is of: the map's own, or a vehicle's asking where it is


class BundleError(SbevError):
    """A bundle that cannot be used: names the file and what is wrong."""


class TensorSpec(BaseModel):
    """One model input or output: name, element type and shape (-1 = any size)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str
    dtype: str
    shape: tuple[int, ...]


class ModelSpec(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    file: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]


class Node(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    id: int
    x: float
    y: float
    theta: float


class Manifest(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    format_version: int
    map_id: str
    map_version: int = Field(ge=1)
    created_utc: str
    bev_spec: BevSpec
    class_names: tuple[str, ...]
    topo: dict[str, float]
    nodes: tuple[Node, ...]
    embedding_dim: int = Field(gt=0)
    faiss_index: str
    faiss_rows: int = Field(gt=0)
    faiss_row_to_node: str  # .npy of int64, one node id per index row
    node_average: str | None = None  # .npy (nodes, S, S) uint8: each node's usual S-BEV, in its own frame
    keyframes: str | None = None  # .npy (K, S, S) uint8: training frames' S-BEVs, a few metres apart
    keyframe_poses: str | None = None  # .npy (K, 3) float64: their poses [x_m, y_m, theta_rad] in the map frame
    encoder: ModelSpec
    regressor: ModelSpec
    segmenter: ModelSpec | None = None
    segmenter_config: dict[str, Any] | None = None  # OnnxSegmenterConfig fields, model_path relative
    measurement_covariance: tuple[tuple[float, float, float], ...]  # of the regressor's fine pose
    # maps made before registration existed say nothing: their measurements are the regressor's
    fine_pose: FinePoseConfig = FinePoseConfig(method="regressor")
    fine_pose_covariance: dict[str, tuple[tuple[float, float, float], ...]] = {}  # method -> its covariance
    stereo: dict[str, Any]
    # maps made before it existed say nothing: their queries use the map's own settings
    query_stereo: dict[str, Any] | None = None
    training: dict[str, Any]
    metrics: dict[str, Any] = {}
    timings_s: dict[str, float] = {}
    files: dict[str, str]  # name -> sha256

    def stereo_config(self, side: Side) -> StereoConfig:
        """The stereo settings the map's S-BEVs were made with (``side="map"``) or its queries' S-BEVs are
        to be made with (``"query"``: the same matcher, possibly a stricter cut of doubtful pixels)."""
        return StereoConfig.model_validate(self.stereo_settings(side))

    def stereo_settings(self, side: Side) -> dict[str, Any]:
        """:meth:`stereo_config` as saved (what cache keys hold)."""
        if side not in ("map", "query"):
            raise BundleError(f"stereo side must be map or query, not {side!r}")
        return self.query_stereo if side == "query" and self.query_stereo is not None else self.stereo

    def covariance(self, fine_pose: str) -> tuple[tuple[float, float, float], ...] | None:
        """The measurement covariance (vehicle frame) of a fine pose, None where the map has none."""
        return self.measurement_covariance if fine_pose == "regressor" else self.fine_pose_covariance.get(fine_pose)


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass(frozen=True)
class Bundle:
    """A validated bundle on disk (extracted when it came as an archive)."""

    manifest: Manifest
    root: Path
    source: Path

    def path(self, name: str) -> Path:
        return self.root / name

    @property
    def nodes_map(self) -> np.ndarray:
        return np.array([[n.x, n.y, n.theta] for n in self.manifest.nodes], dtype=np.float64)

    def row_to_node(self) -> np.ndarray:
        return np.load(self.path(self.manifest.faiss_row_to_node), allow_pickle=False)

    def segmenter(self, intra_op_threads: int | None = None):
        """The bundle's ONNX segmenter, or None for a map built on ground-truth labels."""
        from sbev.segmentation import OnnxSegmenter, OnnxSegmenterConfig

        m = self.manifest
        if m.segmenter is None or m.segmenter_config is None:
            return None
        fields = {**m.segmenter_config, "model_path": self.path(m.segmenter.file)}
        if intra_op_threads is not None:
            fields["intra_op_threads"] = intra_op_threads
        return OnnxSegmenter(OnnxSegmenterConfig.model_validate(fields))

    def node_average(self) -> np.ndarray | None:
        name = self.manifest.node_average
        return None if name is None else np.load(self.path(name), allow_pickle=False)

    def keyframes(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(rasters (K, S, S), poses_map (K, 3)) or None for a map made without them."""
        m = self.manifest
        if m.keyframes is None or m.keyframe_poses is None:
            return None
        return np.load(self.path(m.keyframes), allow_pickle=False), np.load(
            self.path(m.keyframe_poses), allow_pickle=False
        )


def write_bundle(staging: Path, manifest: dict, out: Path) -> Path:
    """Add checksums, write ``manifest.json`` and move ``staging`` to ``out`` (a ``.tar.gz`` or a
    directory) atomically: a temporary sibling first, then a rename."""
    staging = Path(staging)
    files = {p.name: sha256_file(p) for p in sorted(staging.iterdir()) if p.is_file() and p.name != "manifest.json"}
    manifest = {**manifest, "files": files, "format_version": FORMAT_VERSION}
    Manifest.model_validate(manifest)  # never write what we would refuse to load
    (staging / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if out.name.endswith((".tar.gz", ".tgz")):
        with tarfile.open(tmp, "w:gz") as tar:
            for p in sorted(staging.iterdir()):
                tar.add(p, arcname=p.name, recursive=False)
        os.replace(tmp, out)
    else:
        shutil.copytree(staging, tmp)
        if out.exists():  # move the old one aside first, so `out` is never half-written
            old = out.parent / f".{out.name}.old-{os.getpid()}"
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old)
        else:
            os.replace(tmp, out)
    return out


def _safe_extract(archive: Path, dest: Path) -> None:
    try:
        tar = tarfile.open(archive, "r:*")
    except (tarfile.TarError, OSError) as exc:
        raise BundleError(f"{archive}: not a readable tar archive ({exc})") from None
    with tar:
        members = tar.getmembers()
        if len(members) > MAX_MEMBERS:
            raise BundleError(f"{archive}: {len(members)} members, at most {MAX_MEMBERS} allowed")
        for m in members:
            name = m.name
            if name.startswith("/") or ".." in Path(name).parts or "/" in name.strip("./"):
                raise BundleError(f"{archive}: member {name!r} is not a plain file name at the top level")
            if not m.isfile():
                raise BundleError(f"{archive}: member {name!r} is not a regular file (links and devices are refused)")
            if m.size > MAX_MEMBER_BYTES:
                raise BundleError(f"{archive}: member {name!r} is {m.size} bytes, over the limit")
        for m in members:
            src = tar.extractfile(m)
            assert src is not None  # regular file, checked above
            with src, open(dest / Path(m.name).name, "wb") as dst:
                shutil.copyfileobj(src, dst)


def _check_onnx(path: Path, spec: ModelSpec, what: str) -> None:
    import onnx

    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception as exc:  # onnx raises several untyped errors
        raise BundleError(f"{path.name}: {what} is not a valid ONNX model ({exc})") from None
    for init in model.graph.initializer:
        if init.data_location == onnx.TensorProto.EXTERNAL:
            raise BundleError(f"{path.name}: {what} uses external data ({init.name}); bundles must be self-contained")
    try:
        onnx.checker.check_model(model)
    except Exception as exc:
        raise BundleError(f"{path.name}: {what} is not a valid ONNX model ({exc})") from None
    for kind, declared, actual in (
        ("input", spec.inputs, model.graph.input),
        ("output", spec.outputs, model.graph.output),
    ):
        names = [v.name for v in actual]
        for t in declared:
            if t.name not in names:
                raise BundleError(f"{path.name}: {what} has no {kind} {t.name!r} (it has {names})")
            dims = actual[names.index(t.name)].type.tensor_type.shape.dim
            got = tuple(d.dim_value if d.HasField("dim_value") else -1 for d in dims)
            if len(got) != len(t.shape) or any(
                g != s and s != -1 and g != -1 for g, s in zip(got, t.shape, strict=True)
            ):
                raise BundleError(f"{path.name}: {what} {kind} {t.name!r} has shape {got}, manifest says {t.shape}")


def load_bundle(path: Path | str, workdir: Path | None = None) -> Bundle:
    """Open and fully validate a bundle (directory or archive)."""
    source = Path(path)
    if source.is_dir():
        root = source
    elif source.is_file():
        root = Path(tempfile.mkdtemp(prefix="sbev-bundle-", dir=workdir))
        try:
            _safe_extract(source, root)
        except BaseException:
            shutil.rmtree(root, ignore_errors=True)
            raise
    else:
        raise BundleError(f"{source}: no such bundle")
    try:
        bundle = _validate(root, source)
    except BaseException:
        if root != source:
            shutil.rmtree(root, ignore_errors=True)
        raise
    if root != source:
        # the extraction lives as long as the Bundle (it reads some files lazily), then goes;
        # a caller that renamed it away (the service's map store) keeps it
        weakref.finalize(bundle, shutil.rmtree, root, True)
    return bundle


def _plain_npy(root: Path, source: Path, m: Manifest, name: str) -> np.ndarray:
    if name not in m.files:
        raise BundleError(f"{source}: manifest names {name!r}, which is not in the bundle")
    try:
        return np.load(root / name, allow_pickle=False)
    except ValueError as exc:
        raise BundleError(f"{name}: not a plain .npy array ({exc})") from None


def _class_rasters(root: Path, source: Path, m: Manifest, name: str, count: int | None) -> np.ndarray:
    """A named (count or any, S, S) uint8 array of the map's class ids, checked."""
    arr = _plain_npy(root, source, m, name)
    size = m.bev_spec.size_px
    shape_ok = arr.ndim == 3 and arr.shape[1:] == (size, size) and (count is None or len(arr) == count)
    if not shape_ok or arr.dtype != np.uint8 or arr.max(initial=0) >= len(m.class_names):
        raise BundleError(f"{name}: must be {count if count is not None else 'K'}x{size}x{size} uint8 class ids")
    return arr


def _validate(root: Path, source: Path) -> Bundle:
    mpath = root / "manifest.json"
    if not mpath.is_file():
        raise BundleError(f"{source}: no manifest.json")
    try:
        raw = json.loads(mpath.read_text())
    except ValueError as exc:
        raise BundleError(f"{source}: manifest.json is not JSON ({exc})") from None
    if raw.get("format_version") != FORMAT_VERSION:
        raise BundleError(f"{source}: format version {raw.get('format_version')!r}, this build reads {FORMAT_VERSION}")
    try:
        m = Manifest.model_validate(raw)
    except ValidationError as exc:
        raise BundleError(f"{source}: manifest.json: {validation_message(exc, '')}") from None
    present = {p.name for p in root.iterdir() if p.is_file() and p.name != "manifest.json"}
    if present != set(m.files):
        raise BundleError(f"{source}: files {sorted(present ^ set(m.files))} differ from the manifest's list")
    for name, digest in m.files.items():
        if sha256_file(root / name) != digest:
            raise BundleError(f"{source}: {name}: sha256 does not match the manifest")
    named = [m.faiss_index, m.faiss_row_to_node, m.encoder.file, m.regressor.file] + (
        [m.segmenter.file] if m.segmenter else []
    )
    for name in named:
        if name not in m.files:
            raise BundleError(f"{source}: manifest names {name!r}, which is not in the bundle")
    _check_onnx(root / m.encoder.file, m.encoder, "encoder")
    _check_onnx(root / m.regressor.file, m.regressor, "regressor")
    if m.segmenter is not None:
        _check_onnx(root / m.segmenter.file, m.segmenter, "segmenter")
    import faiss

    try:
        index = faiss.read_index(str(root / m.faiss_index))
    except RuntimeError as exc:
        raise BundleError(f"{m.faiss_index}: not a FAISS index ({str(exc).splitlines()[0]})") from None
    if index.d != m.embedding_dim or index.ntotal != m.faiss_rows:
        raise BundleError(
            f"{m.faiss_index}: {index.ntotal} rows of {index.d} dims, manifest says {m.faiss_rows} of {m.embedding_dim}"
        )
    try:
        rows = np.load(root / m.faiss_row_to_node, allow_pickle=False)
    except ValueError as exc:
        raise BundleError(f"{m.faiss_row_to_node}: not a plain .npy array ({exc})") from None
    if rows.shape != (m.faiss_rows,) or rows.dtype.kind not in "iu" or rows.min() < 0 or rows.max() >= len(m.nodes):
        raise BundleError(f"{m.faiss_row_to_node}: must hold {m.faiss_rows} node ids in 0..{len(m.nodes) - 1}")
    if m.node_average is not None:
        _class_rasters(root, source, m, m.node_average, len(m.nodes))
    if (m.keyframes is None) != (m.keyframe_poses is None):
        raise BundleError(f"{source}: keyframes and keyframe_poses come together")
    if m.keyframes is not None:
        kf = _class_rasters(root, source, m, m.keyframes, None)
        kf_poses = _plain_npy(root, source, m, m.keyframe_poses)
        if kf_poses.shape != (len(kf), 3) or kf_poses.dtype.kind != "f" or not np.all(np.isfinite(kf_poses)):
            raise BundleError(f"{m.keyframe_poses}: must be {len(kf)} x 3 finite poses")
    if [n.id for n in m.nodes] != list(range(len(m.nodes))):
        raise BundleError(f"{source}: node ids must be 0..{len(m.nodes) - 1} in order")
    for name, value in [("measurement_covariance", m.measurement_covariance)] + [
        (f"fine_pose_covariance.{k}", v) for k, v in m.fine_pose_covariance.items()
    ]:
        cov = np.array(value)
        if cov.shape != (3, 3) or not np.allclose(cov, cov.T) or np.any(np.linalg.eigvalsh(cov) <= 0):
            raise BundleError(f"{source}: {name} must be a symmetric positive-definite 3x3 matrix")
    if m.fine_pose.method != "regressor" and m.fine_pose.method not in m.fine_pose_covariance:
        raise BundleError(f"{source}: fine_pose {m.fine_pose.method!r} has no entry in fine_pose_covariance")
    if m.fine_pose.method == "register" and m.node_average is None:
        raise BundleError(f"{source}: fine_pose 'register' needs node_average rasters")
    return Bundle(manifest=m, root=root, source=source)
