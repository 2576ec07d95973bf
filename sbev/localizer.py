"""The localizer: S-BEV -> embedding (ONNX encoder) -> nearest map embedding (FAISS) -> node,
then [one-hot(node), embedding] -> pose relative to the node (ONNX regressor) -> global pose.

Safe to call from several threads: onnxruntime sessions and FAISS searches only read.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sbev.bundle import Bundle, BundleError
from sbev.errors import BevError
from sbev.geometry import se2_compose, wrap_angle


def one_hot(rasters: np.ndarray, num_classes: int) -> np.ndarray:
    """(N, S, S) uint8 class ids -> (N, C, S, S) float32 one-hot (channel 0 = empty)."""
    rasters = np.asarray(rasters)
    if rasters.max(initial=0) >= num_classes:
        raise BevError(f"S-BEV holds class id {int(rasters.max())}, the map knows {num_classes} classes")
    out = np.zeros((rasters.shape[0], num_classes) + rasters.shape[1:], dtype=np.float32)
    np.put_along_axis(out, rasters[:, None].astype(np.int64), 1.0, axis=1)
    return out


def rel_pose_from_output(out: np.ndarray, scale_m: float) -> np.ndarray:
    """Regressor output (N, 4) [x/scale, y/scale, cos, sin] -> (N, 3) relative poses."""
    return np.stack([out[:, 0] * scale_m, out[:, 1] * scale_m, wrap_angle(np.arctan2(out[:, 3], out[:, 2]))], axis=1)


@dataclass(frozen=True)
class Measurement:
    node: int
    pose_rel: np.ndarray  # (3,) in the node's frame
    pose_map: np.ndarray  # (3,) node * rel
    distance: float  # squared L2 embedding distance to the match
    candidates: tuple[tuple[int, float], ...]  # (node, distance) of the k nearest rows


class Localizer:
    def __init__(self, bundle: Bundle, intra_op_threads: int = 1, k: int = 5):
        import faiss
        import onnxruntime as ort

        m = bundle.manifest
        self.bundle = bundle
        self.spec = m.bev_spec
        self.num_classes = len(m.class_names)
        self.nodes_map = bundle.nodes_map
        self.row_to_node = bundle.row_to_node()
        self.k = max(1, min(k, m.faiss_rows))
        self.scale_m = float(m.training.get("pose_scale_m", 1.0))
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = intra_op_threads
        opts.inter_op_num_threads = 1
        try:
            self._encoder = ort.InferenceSession(
                str(bundle.path(m.encoder.file)), opts, providers=["CPUExecutionProvider"]
            )
            self._regressor = ort.InferenceSession(
                str(bundle.path(m.regressor.file)), opts, providers=["CPUExecutionProvider"]
            )
        except Exception as exc:
            raise BundleError(f"{bundle.source}: cannot start the models ({exc})") from None
        self._enc_in = m.encoder.inputs[0].name
        self._reg_in = m.regressor.inputs[0].name
        self._index = faiss.read_index(str(bundle.path(m.faiss_index)))

    def check_raster(self, raster: np.ndarray) -> None:
        n = self.spec.size_px
        if raster.ndim != 2 or raster.shape != (n, n) or raster.dtype != np.uint8:
            raise BevError(f"S-BEV must be a {n}x{n} uint8 raster, got {raster.shape} {raster.dtype}")

    def encode(self, rasters: np.ndarray) -> np.ndarray:
        """(N, S, S) uint8 -> (N, D) float32 embeddings."""
        return self._encoder.run(None, {self._enc_in: one_hot(rasters, self.num_classes)})[0].astype(np.float32)

    def regress(self, nodes: np.ndarray, embeddings: np.ndarray) -> np.ndarray:
        """Relative poses (N, 3) of embeddings given their nodes."""
        hot = np.zeros((len(nodes), len(self.nodes_map)), np.float32)
        hot[np.arange(len(nodes)), nodes] = 1.0
        out = self._regressor.run(None, {self._reg_in: np.concatenate([hot, embeddings], axis=1)})[0]
        return rel_pose_from_output(out, self.scale_m)

    def localize_batch(self, rasters: np.ndarray) -> list[Measurement]:
        rasters = np.asarray(rasters)
        for r in rasters:
            self.check_raster(r)
        emb = self.encode(rasters)
        dist, rows = self._index.search(emb, self.k)
        nodes = self.row_to_node[rows[:, 0]]
        rel = self.regress(nodes, emb)
        glob = se2_compose(self.nodes_map[nodes], rel)
        return [
            Measurement(
                int(nodes[i]),
                rel[i],
                glob[i],
                float(dist[i, 0]),
                tuple((int(self.row_to_node[r]), float(d)) for r, d in zip(rows[i], dist[i], strict=True) if r >= 0),
            )
            for i in range(len(rasters))
        ]

    def localize(self, raster: np.ndarray) -> Measurement:
        return self.localize_batch(raster[None])[0]
