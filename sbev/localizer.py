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
    out = np.empty((rasters.shape[0], num_classes) + rasters.shape[1:], dtype=np.float32)
    classes = np.arange(num_classes, dtype=rasters.dtype).reshape((1, num_classes) + (1,) * (rasters.ndim - 1))
    np.equal(rasters[:, None], classes, out=out)  # one comparison per class: faster than a scatter
    return out


def rel_pose_from_output(out: np.ndarray, scale_m: float) -> np.ndarray:
    """Regressor output (N, 4) [x/scale, y/scale, cos, sin] -> (N, 3) relative poses."""
    return np.stack([out[:, 0] * scale_m, out[:, 1] * scale_m, wrap_angle(np.arctan2(out[:, 3], out[:, 2]))], axis=1)


@dataclass(frozen=True)
class Measurement:
    node: int
    pose_rel: np.ndarray  # (3,) in the node's frame
    pose_map: np.ndarray  # (3,) node * rel
    distance: float  # squared L2 embedding distance to the chosen node's nearest row
    candidates: tuple[tuple[int, float], ...]  # (node, distance) of the k nearest rows searched


def vote_nodes(rows_node: np.ndarray) -> np.ndarray:
    """k-NN vote: per query, the node with the largest rank-weighted count among its k nearest
    rows (weight 1 / (1 + rank)); a tie goes to the node of the nearest row. (N, k) -> (N,)."""
    weights = 1.0 / (1.0 + np.arange(rows_node.shape[1]))
    out = np.empty(len(rows_node), np.int64)
    for i, nodes in enumerate(rows_node):
        ok = nodes >= 0
        if not ok.any():
            out[i] = -1
            continue
        score: dict[int, float] = {}
        for n, w in zip(nodes[ok], weights[ok], strict=True):
            score[int(n)] = score.get(int(n), 0.0) + float(w)
        best = max(score.values())
        out[i] = next(int(n) for n in nodes[ok] if score[int(n)] == best)  # nearest among the best
    return out


def nodes_in_prior(
    nodes_map: np.ndarray,
    mean_map: np.ndarray,
    cov: np.ndarray,
    reach_m: float,
    reach_rad: float,
    chi2: float = 9.21,
) -> np.ndarray:
    """Node ids a vehicle at ``mean_map`` (x, y, theta) with covariance ``cov`` can be assigned to:
    inside the position ellipse widened by ``reach_m`` (how far a frame may be from its node) and
    within ``reach_rad`` plus three heading sigmas."""
    d = nodes_map[:, :2] - mean_map[:2]
    s = cov[:2, :2] + np.eye(2) * reach_m**2
    m2 = np.einsum("ni,ij,nj->n", d, np.linalg.inv(s), d)
    heading_ok = np.abs(wrap_angle(nodes_map[:, 2] - mean_map[2])) <= reach_rad + 3.0 * np.sqrt(max(cov[2, 2], 0.0))
    return np.nonzero((m2 <= chi2) & heading_ok)[0]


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
        # (long, lat, theta) noise of a measurement whose node is right; wrong nodes are the gate's job
        self.covariance_vehicle = np.asarray(m.measurement_covariance, dtype=np.float64)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = intra_op_threads
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL  # fuses Conv+Relu: 3x faster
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
        self._rows_of_node = [np.nonzero(self.row_to_node == n)[0] for n in range(len(self.nodes_map))]
        self.reach_m = float(m.topo.get("translation_m", 20.0))
        self.reach_rad = float(np.deg2rad(m.topo.get("heading_deg", 30.0)))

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

    def search(
        self, embeddings: np.ndarray, k: int, allowed_nodes: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest index rows (squared L2, row ids; -1 where fewer exist), optionally only
        among the rows of ``allowed_nodes``."""
        import faiss

        if allowed_nodes is None:
            return self._index.search(embeddings, k)
        rows = np.concatenate([self._rows_of_node[n] for n in allowed_nodes] or [np.zeros(0, np.int64)])
        if not len(rows):
            return np.full((len(embeddings), k), np.inf, np.float32), np.full((len(embeddings), k), -1, np.int64)
        params = faiss.SearchParameters(sel=faiss.IDSelectorBatch(rows.astype(np.int64)))
        return self._index.search(embeddings, k, params=params)

    def measure(
        self, embeddings: np.ndarray, vote_k: int = 1, allowed_nodes: np.ndarray | None = None
    ) -> list[Measurement]:
        """Embeddings -> node (nearest row, or a k-NN vote over ``vote_k`` rows) -> pose."""
        k = max(self.k, vote_k)
        dist, rows = self.search(embeddings, k, allowed_nodes)
        rows_node = np.where(rows >= 0, self.row_to_node[np.maximum(rows, 0)], -1)
        nodes = vote_nodes(rows_node[:, :vote_k]) if vote_k > 1 else rows_node[:, 0]
        if np.any(nodes < 0):
            raise BevError("no map rows to search (empty prior region)")
        rel = self.regress(nodes, embeddings)
        glob = se2_compose(self.nodes_map[nodes], rel)
        out = []
        for i in range(len(embeddings)):
            own = rows_node[i] == nodes[i]
            out.append(
                Measurement(
                    int(nodes[i]),
                    rel[i],
                    glob[i],
                    float(dist[i][own][0]),
                    tuple((int(n), float(d)) for n, d in zip(rows_node[i], dist[i], strict=True) if n >= 0),
                )
            )
        return out

    def localize_batch(
        self, rasters: np.ndarray, vote_k: int = 1, allowed_nodes: np.ndarray | None = None
    ) -> list[Measurement]:
        rasters = np.asarray(rasters)
        for r in rasters:
            self.check_raster(r)
        return self.measure(self.encode(rasters), vote_k, allowed_nodes)

    def localize(self, raster: np.ndarray, vote_k: int = 1, allowed_nodes: np.ndarray | None = None) -> Measurement:
        return self.localize_batch(raster[None], vote_k, allowed_nodes)[0]
