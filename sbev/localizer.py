"""The localizer: S-BEV -> embedding (ONNX encoder) -> nearest map embedding (FAISS) -> node,
then [one-hot(node), embedding] -> pose relative to the node (ONNX regressor) -> global pose.

With ``fine_pose="register"`` (the bundle says which, the caller may override) the regressor's
pose is only the first guess: the S-BEV is registered against the reference S-BEV of each of
the nearest distinct nodes (:mod:`sbev.register`), the best agreement wins, and the measurement's
node is the map node nearest to the pose that results.

Safe to call from several threads: onnxruntime sessions and FAISS searches only read.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, get_args

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sbev.bundle import Bundle, BundleError
from sbev.errors import BevError
from sbev.geometry import se2_compose, se2_relative, wrap_angle
from sbev.keyframe_fill import KeyframeFillConfig
from sbev.register import FinePoseConfig, KeyframeCoarse, KeyframeRefiner, Registrar
from sbev.topo import TopoConfig, TopoMap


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
    distance: float  # squared L2 embedding distance to the nearest row of the node matched (registered against)
    candidates: tuple[tuple[int, float], ...]  # (node, distance) of the k nearest rows searched
    score: float | None = None  # registration agreement (fine_pose="register"), else None
    direct: bool = False  # registered straight against keyframes from a trusted prior (no node step)
    spread_long_m: float = float("nan")  # a direct registration's spread along the road (NaN: not direct)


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


# a prior heading sigma from which on the prior's heading is no guess at all (a GNSS start: pi)
HEADING_UNKNOWN_RAD = 1.0

FINE_POSES: tuple[str, ...] = get_args(FinePoseConfig.model_fields["method"].annotation)


# The run-time choices a suite also states (sbev.evaluation.suite): one declaration, its default and
# its description, for both. Pydantic takes no plain default inside Annotated, and a default_factory
# leaves the JSON schema without one: each also writes its default into the schema.
DEFAULT_KEYFRAME_COARSE: KeyframeCoarse = "each"
KeyframeCoarseField = Annotated[
    KeyframeCoarse,
    Field(
        default_factory=lambda: DEFAULT_KEYFRAME_COARSE,
        description="registration's near step: heading search against each keyframe, or the nearest alone",
        json_schema_extra={"default": DEFAULT_KEYFRAME_COARSE},
    ),
]
KeyframeFillField = Annotated[
    KeyframeFillConfig | None,
    Field(
        default_factory=KeyframeFillConfig,
        description="keyframes filled from those around them where the map's camera rarely sees "
        "(sbev.keyframe_fill); None (a suite's null): each keyframe as it saw",
        json_schema_extra=lambda schema: schema.update(default=KeyframeFillConfig().model_dump()),
    ),
]


class LocalizerOptions(BaseModel):
    """How a map is served, beside what the map itself says: a user's run-time choices, one object
    from the CLI, a suite or the service's settings down to every ``Localizer`` (the server's and
    its tracking workers' alike). Changing them never changes a map or its cache key."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    fine_pose: str | None = Field(None, description="regressor or register; None: the map's own (its manifest)")
    keyframe_coarse: KeyframeCoarseField
    keyframe_fill: KeyframeFillField

    @classmethod
    def from_flags(
        cls, fine_pose: str | None = None, keyframe_coarse: KeyframeCoarse = "each", keyframe_fill: bool = True
    ) -> LocalizerOptions:
        """The options a command line or an environment variable gives: the fill on (its defaults) or off."""
        return cls(
            fine_pose=fine_pose,
            keyframe_coarse=keyframe_coarse,
            keyframe_fill=KeyframeFillConfig() if keyframe_fill else None,
        )


def prior_window(
    node_theta_rad: np.ndarray,
    cov_map: np.ndarray,
    sigmas: float,
    margin_m: float = 1.0,
    margin_rad: float = float(np.deg2rad(1.0)),
) -> np.ndarray:
    """(M, 3) half-windows along each node's x and y (m) and in heading (rad) that hold ``sigmas``
    standard deviations of covariances ``cov_map`` (M, 3, 3) given in the map frame, plus margins."""
    c, s = np.cos(node_theta_rad), np.sin(node_theta_rad)
    xx, yy, xy = cov_map[:, 0, 0], cov_map[:, 1, 1], cov_map[:, 0, 1]
    along = c * c * xx + 2 * c * s * xy + s * s * yy  # u' S u for the node's axes u = (c, s), (-s, c)
    across = s * s * xx - 2 * c * s * xy + c * c * yy
    spread = np.sqrt(np.maximum(np.stack([along, across, cov_map[:, 2, 2]], axis=1), 0.0))
    return sigmas * spread + np.array([margin_m, margin_m, margin_rad])


def register_each(registrar: Registrar, rasters: np.ndarray, nodes: np.ndarray, guesses_rel: np.ndarray) -> np.ndarray:
    """Each raster registered against its given node from its guess: poses (N, 3) relative to them."""
    return np.stack(
        [registrar.register(r, int(n), g).pose_rel for r, n, g in zip(rasters, nodes, guesses_rel, strict=True)]
    )


def register_candidates(
    registrar: Registrar,
    rasters: np.ndarray,
    nodes: np.ndarray,
    rows_node: np.ndarray,
    regress: Callable[[np.ndarray, np.ndarray], np.ndarray],
    n_candidates: int,
    windows: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """Per query: register against the chosen node and the next distinct retrieved nodes (up to
    ``n_candidates`` in all), each from the guess ``regress(nodes, query_ids)`` gives for that
    node (and within ``windows(nodes, query_ids)`` (M, 3) half-windows, m, m and rad, where given);
    keep the best coarse agreement and refine it. Returns the nodes, poses relative to them and
    the scores."""
    cands = [
        list(dict.fromkeys([int(nodes[i])] + [int(n) for n in rows_node[i] if n >= 0]))[:n_candidates]
        for i in range(len(nodes))
    ]
    flat_q = np.concatenate([np.full(len(c), i) for i, c in enumerate(cands)])
    flat_n = np.concatenate([np.array(c, np.int64) for c in cands])
    guesses = regress(flat_n, flat_q)
    halves = windows(flat_n, flat_q) if windows is not None else None
    best_node, best_rel = nodes.copy(), np.zeros((len(nodes), 3))
    best_score = [float("-inf")] * len(nodes)
    start = 0
    for q, c in enumerate(cands):
        part = slice(start, start + len(c))
        i, r = registrar.register_best(rasters[q], c, guesses[part], None if halves is None else halves[part])
        best_node[q], best_rel[q], best_score[q] = c[i], r.pose_rel, r.score
        start += len(c)
    return best_node, best_rel, best_score


def keyframes_by_node(topo: TopoMap, keyframe_poses_map: np.ndarray) -> list[np.ndarray]:
    """Keyframe ids per node (each keyframe belongs to the node its pose is assigned to)."""
    node = topo.assign(keyframe_poses_map).node if len(keyframe_poses_map) else np.zeros(0, np.int64)
    return [np.nonzero(node == n)[0] for n in range(len(topo.nodes_map))]


def relocalize_after_node_step(
    refiner: KeyframeRefiner, topo: TopoMap, by_node: list[np.ndarray], rasters: np.ndarray, poses_map: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The keyframe step without a prior: each raster against every keyframe of the node its
    node-step pose ``poses_map`` (N, 3) lies in, and those nearest that pose. Poses (N, 3) in the
    map frame and scores (N,), NaN where there were no keyframes to try."""
    out, scores = np.full((len(rasters), 3), np.nan), np.full(len(rasters), np.nan)
    at = topo.assign(poses_map).node
    for i in range(len(rasters)):
        out[i], scores[i] = refiner.relocalize(rasters[i], np.union1d(by_node[at[i]], refiner.near(poses_map[i])))
    return out, scores


def fine_by_keyframes(
    refiner: KeyframeRefiner,
    by_node: list[np.ndarray],
    rasters: np.ndarray,
    nodes_map: np.ndarray,
    nodes: np.ndarray,
    fallback_rel: np.ndarray,
) -> np.ndarray:
    """Table II with keyframes: each raster relocalized over its given node's keyframes, relative
    to that node (N, 3); ``fallback_rel`` where the node has none."""
    rel = np.array(fallback_rel, np.float64, copy=True)
    for i, n in enumerate(nodes):
        pose, score = refiner.relocalize(rasters[i], by_node[int(n)])
        if np.isfinite(score):
            rel[i] = se2_relative(nodes_map[int(n)], pose)
    return rel


# The least share of an S-BEV's cells a measurement needs filled. Both shipped suites' S-BEVs fill 3.2 % or
# more in every weather once five frames are accumulated (KITTI 00 night's first frame, one frame
# alone, 1.0 %: tracking's anchor_min_fill keeps such from starting a filter); a blank one (a covered or black camera)
# was matched all the same, registered against nothing (score 0), and a session sent nothing but
# blank ones had its filter started from them.
MIN_FILLED_SHARE = 0.01


def filled_share(raster: np.ndarray) -> float:
    """Share of an S-BEV's cells that hold a class (0 is empty)."""
    return float(np.count_nonzero(raster)) / max(1, raster.size)


class Localizer:
    def __init__(
        self,
        bundle: Bundle,
        intra_op_threads: int = 1,
        k: int = 5,
        options: LocalizerOptions = LocalizerOptions(),
        min_filled_share: float = MIN_FILLED_SHARE,
    ):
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
        self.options = options
        self.fine_pose = options.fine_pose or m.fine_pose.method
        self.min_filled_share = float(min_filled_share)
        if self.fine_pose not in FINE_POSES:
            raise BevError(f"fine pose {self.fine_pose!r}: known are {', '.join(FINE_POSES)}")
        # (long, lat, theta) noise of a measurement whose node is right; wrong nodes are the gate's job
        cov = m.covariance(self.fine_pose)
        if cov is None:
            raise BundleError(
                f"{bundle.source}: the map has no measurement covariance for fine pose {self.fine_pose!r}"
            )
        self.covariance_vehicle = np.asarray(cov, dtype=np.float64)
        self.registrar: Registrar | None = None
        self.refiner: KeyframeRefiner | None = None
        keyframes = None
        if self.fine_pose == "register":
            references = bundle.node_average()
            if references is None:
                raise BundleError(f"{bundle.source}: registration needs the map's node_average rasters")
            self.registrar = Registrar(references, self.spec, m.class_names, m.fine_pose.search)
            keyframes = bundle.keyframes()
        self.register_candidates = m.fine_pose.candidates
        self.topo = TopoMap(self.nodes_map, TopoConfig(**m.topo))
        self._keyframes_of_node: list[np.ndarray] = []
        if self.registrar is not None and keyframes is not None:  # maps made before keyframes stop at the nodes
            self.refiner = KeyframeRefiner(
                *keyframes,
                self.spec,
                m.class_names,
                m.fine_pose.keyframes,
                relocalize_deg=m.fine_pose.search.search_deg,
                coarse=options.keyframe_coarse,
                fill=options.keyframe_fill,
            )
            self._keyframes_of_node = keyframes_by_node(self.topo, keyframes[1])
        # how much of an S-BEV the map's camera fills (its keyframes as seen, median; NaN on a map
        # without them): what a query's fill is compared with where sparse ones must not start a
        # filter. Read for the regressor too, which keeps no keyframes.
        seen = keyframes if keyframes is not None else bundle.keyframes()
        self.map_filled_share = (
            float(np.median([filled_share(r) for r in seen[0]])) if seen is not None and len(seen[0]) else float("nan")
        )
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

    def has_content(self, raster: np.ndarray) -> bool:
        """Enough of the S-BEV is filled to say where it was seen (see ``MIN_FILLED_SHARE``)."""
        return filled_share(raster) >= self.min_filled_share

    def check_content(self, raster: np.ndarray) -> None:
        if not self.has_content(raster):
            raise BevError(
                f"S-BEV has {np.count_nonzero(raster)} of {raster.size} cells filled ({filled_share(raster):.1%}); "
                f"at least {self.min_filled_share:.0%} are needed to localize (a covered or dark camera?)"
            )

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
        self,
        embeddings: np.ndarray | None,
        vote_k: int = 1,
        allowed_nodes: np.ndarray | None = None,
        rasters: np.ndarray | None = None,
        prior_map: np.ndarray | None = None,
        prior_cov: np.ndarray | None = None,
        prior_sigmas: float = 3.0,
        direct: bool = False,
        timings_ms: dict[str, float] | None = None,
        climb: bool = False,
    ) -> list[Measurement]:
        """Embeddings -> node (nearest row, or a k-NN vote over ``vote_k`` rows) -> pose. With
        registration, ``rasters`` (the S-BEVs the embeddings came from) are required, and the
        search starts from ``prior_map`` (N, 3), a tracker's predicted poses, where given, else
        from the regressor's pose; with ``prior_cov`` (N, 3, 3) too, it reaches ``prior_sigmas``
        standard deviations (plus a metre, and a degree) along each of the node's axes and in
        heading, at most the map's window. ``direct`` (with a prior, on a map with keyframes):
        the prior is trusted to be near, so the node references are skipped and each S-BEV is
        registered straight against the keyframes near its prior (where none is near, the node
        step runs as usual); with ``climb`` too, the prior is trusted to lie within a few cells and
        registration climbs from it instead of searching the window. ``embeddings`` None: the
        rasters are encoded here, and only those the node step needs (a direct measurement neither
        encodes nor searches: no candidates, distance NaN), their time in ``timings_ms["encode"]`` where given."""
        if embeddings is None and rasters is None:
            raise BevError("measure needs the embeddings or the S-BEV rasters")
        n = len(rasters) if embeddings is None else len(embeddings)
        if self.registrar is not None and (rasters is None or len(rasters) != n):
            raise BevError("registration needs the S-BEV rasters with their embeddings")
        prior = None if prior_map is None else np.asarray(prior_map, np.float64).reshape(n, 3)
        cov = None if prior_cov is None else np.asarray(prior_cov, np.float64).reshape(n, 3, 3)
        glob = np.full((n, 3), np.nan)
        scores, spreads = np.full(n, np.nan), np.full(n, np.nan)
        if self.registrar is not None and direct and prior is not None and self.refiner is not None:
            windows = None if cov is None else prior_window(prior[:, 2], cov, prior_sigmas)
            glob, scores, spreads = self.refiner.register(rasters, prior, windows, climb)
            # an optimum at the window's edge says the prior is off: the node step decides instead
            scores[self.refiner.at_edge(prior, glob, windows)] = np.nan
        is_direct = np.isfinite(scores)
        spreads[~is_direct] = np.nan  # only a direct measurement's sigma comes from its spread
        todo = np.nonzero(~is_direct)[0]
        k = max(self.k, vote_k)
        dist = np.full((n, k), np.inf, np.float32)
        rows_node = np.full((n, k), -1, np.int64)
        nodes = np.full(n, -1, np.int64)
        matched = nodes.copy()  # the node whose rows (and reference) made the measurement; -1 where direct (none)
        if len(todo):
            if embeddings is None:
                t = time.perf_counter()
                emb = self.encode(rasters[todo])
                if timings_ms is not None:
                    timings_ms["encode"] = (time.perf_counter() - t) * 1e3
            else:
                emb = np.asarray(embeddings)[todo]
            d, rows = self.search(emb, k, allowed_nodes)
            dist[todo], rows_node[todo] = d, np.where(rows >= 0, self.row_to_node[np.maximum(rows, 0)], -1)
            nodes[todo] = vote_nodes(rows_node[todo, :vote_k]) if vote_k > 1 else rows_node[todo, 0]
            if np.any(nodes[todo] < 0):
                raise BevError("no map rows to search (empty prior region)")
            matched[todo] = nodes[todo]
            if self.registrar is None:
                glob[todo] = se2_compose(self.nodes_map[nodes[todo]], self.regress(nodes[todo], emb))
            else:
                glob[todo], matched[todo], scores[todo] = self._register_nodes(
                    emb,
                    rasters[todo],
                    nodes[todo],
                    rows_node[todo],
                    None if prior is None else prior[todo],
                    None if cov is None else cov[todo],
                    prior_sigmas,
                )
        if self.registrar is not None:
            nodes = self.topo.assign(glob).node  # the node the pose is at (it may lie in a neighbour's cell)
        out = []
        for i in range(n):
            own = (rows_node[i] >= 0) & (rows_node[i] == matched[i])
            out.append(
                Measurement(
                    int(nodes[i]),
                    se2_relative(self.nodes_map[nodes[i]], glob[i]),
                    glob[i],
                    float(dist[i][own][0]) if own.any() else float("nan"),
                    tuple((int(n), float(d)) for n, d in zip(rows_node[i], dist[i], strict=True) if n >= 0),
                    None if self.registrar is None else float(scores[i]),
                    bool(is_direct[i]),
                    float(spreads[i]),
                )
            )
        return out

    def _register_nodes(
        self,
        embeddings: np.ndarray,
        rasters: np.ndarray,
        nodes: np.ndarray,
        rows_node: np.ndarray,
        prior: np.ndarray | None,
        cov: np.ndarray | None,
        prior_sigmas: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Registration's first step (node references, from the prior or the regressor) and its
        second (keyframes): poses (N, 3) in the map frame, the nodes registered against, scores."""
        window = None
        if prior is not None:
            guess = lambda n, q: se2_relative(self.nodes_map[n], prior[q])  # noqa: E731
            if cov is not None:
                window = lambda n, q: prior_window(self.nodes_map[n, 2], cov[q], prior_sigmas)  # noqa: E731
        else:
            guess = lambda n, q: self.regress(n, embeddings[q])  # noqa: E731
        retrieved = nodes
        blind = np.zeros(len(nodes), bool)
        if prior is not None and cov is not None:
            blind = cov[:, 2, 2] >= HEADING_UNKNOWN_RAD**2
        if prior is not None:
            # the node whose reference covers the prior competes with the retrieved ones: registered
            # from the prior against a retrieved node 40 m off, the query overlaps nothing (score 0)
            # and the window's edge was taken for a pose (highway, fog, the first frames)
            rows_node = np.concatenate([self.node_under(prior, blind)[:, None], rows_node], axis=1)
        nodes, rel, scores = register_candidates(
            self.registrar, rasters, retrieved, rows_node, guess, self.register_candidates, window
        )
        scores = np.asarray(scores, np.float64)
        if blind.any():
            # a filter started from a GNSS fix knows no heading (sigma pi), its 0 is no guess: the
            # regressor's heading at the prior's position competes with it, the better agreement
            # wins. Seeded with heading 0 alone, a car starting past a corner was matched 84 degrees
            # off. (A filter restarted from a fix keeps its last heading, sigma 0.5 rad: letting the
            # regressor compete there too cost the highway's other lane 0.6 m of lateral error.)
            b = np.nonzero(blind)[0]

            def guess_b(n: np.ndarray, q: np.ndarray) -> np.ndarray:
                g = guess(n, b[q])  # the prior's position in the node's frame ...
                g[:, 2] = self.regress(n, embeddings[b[q]])[:, 2]  # ... and the regressor's heading
                return g

            window_b = lambda n, q: window(n, b[q])  # noqa: E731
            n_b, rel_b, s_b = register_candidates(
                self.registrar, rasters[b], retrieved[b], rows_node[b], guess_b, self.register_candidates, window_b
            )
            better = np.asarray(s_b, np.float64) > scores[b]
            nodes[b[better]], rel[b[better]], scores[b[better]] = n_b[better], rel_b[better], np.asarray(s_b)[better]
        glob = se2_compose(self.nodes_map[nodes], rel)
        if self.refiner is None:
            return glob, nodes, scores
        if prior is None:  # nothing to trust but the node step's node: relocalize over its keyframes
            kf_glob, kf_scores = relocalize_after_node_step(
                self.refiner, self.topo, self._keyframes_of_node, rasters, glob
            )
        else:
            kf_glob, kf_scores, _ = self.refiner.register(rasters, glob)
        found = np.isfinite(kf_scores)
        glob[found], scores[found] = kf_glob[found], kf_scores[found]
        return glob, nodes, scores

    def node_under(self, poses_map: np.ndarray, heading_unknown: np.ndarray) -> np.ndarray:
        """(N,) the node each pose (N, 3) is assigned to; by position alone where its heading is unknown."""
        nodes = self.topo.assign(poses_map).node
        if heading_unknown.any():
            d = np.linalg.norm(poses_map[heading_unknown, None, :2] - self.nodes_map[None, :, :2], axis=2)
            nodes[heading_unknown] = d.argmin(axis=1)
        return nodes

    def fine_given_node(
        self, nodes: np.ndarray, embeddings: np.ndarray, rasters: np.ndarray | None = None
    ) -> np.ndarray:
        """Table II: the fine pose (N, 3) relative to given nodes, by this localizer's fine method
        without a prior: registration over the node's keyframes (as relocalization does), or,
        on maps without them, against the node's reference from the regressor's guess."""
        rel = self.regress(nodes, embeddings)
        if self.registrar is None:
            return rel
        if rasters is None:
            raise BevError("registration needs the S-BEV rasters")
        rel = register_each(self.registrar, rasters, nodes, rel)  # what stands where a node has no keyframes
        if self.refiner is None:
            return rel
        return fine_by_keyframes(self.refiner, self._keyframes_of_node, rasters, self.nodes_map, nodes, rel)

    def localize_batch(
        self, rasters: np.ndarray, vote_k: int = 1, allowed_nodes: np.ndarray | None = None
    ) -> list[Measurement]:
        rasters = np.asarray(rasters)
        for r in rasters:
            self.check_raster(r)
            self.check_content(r)
        return self.measure(None, vote_k, allowed_nodes, rasters)

    def localize(self, raster: np.ndarray, vote_k: int = 1, allowed_nodes: np.ndarray | None = None) -> Measurement:
        return self.localize_batch(raster[None], vote_k, allowed_nodes)[0]
