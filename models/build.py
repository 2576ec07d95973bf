"""``sbev map build``: drives -> segmenter, S-BEVs, autoencoder, FAISS index, regressor -> bundle.

Stages run in order with a progress bar each; the resolved config is saved in the bundle. For a
given seed the build is deterministic on the CPU.
"""

from __future__ import annotations

import datetime as dt
import json
import tempfile
import time
import uuid
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from models.augment import photometric, random_delta
from models.config import MapBuildConfig
from models.losses import node_contrastive
from models.nets import AutoEncoder, Regressor, SegNet
from sbev.bev import warp_sbev
from sbev.bundle import write_bundle
from sbev.camera import resize_nearest
from sbev.dashes import PEAK_KEY, PERIOD_KEY, dash_period
from sbev.datasets import open_drive
from sbev.datasets.drive import Drive
from sbev.errors import ConfigError, DatasetError, SbevError
from sbev.geometry import angle_diff, se2_compose, se2_inverse, se2_relative
from sbev.labels import SBEV_CLASSES
from sbev.localizer import (
    fine_by_keyframes,
    keyframes_by_node,
    one_hot,
    register_candidates,
    register_each,
    rel_pose_from_output,
    relocalize_after_node_step,
)
from sbev.pipeline import drive_sbev_array
from sbev.provenance import software
from sbev.register import KeyframeConfig, KeyframeRefiner, Registrar
from sbev.segmentation import OnnxSegmenter, OnnxSegmenterConfig, read_segmenter_config
from sbev.stereo import StereoConfig
from sbev.topo import TopoConfig, TopoMap, build_topo_map

NUM_CLASSES = SBEV_CLASSES.num_classes
PARITY_TOL = 1e-4
SEG_MEAN = (0.45, 0.45, 0.45)
SEG_STD = (0.25, 0.25, 0.25)


_DEVICE = torch.device("cpu")  # set by main() from the config


def _t(array: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(array).to(_DEVICE)


class BuildError(SbevError):
    """Input that cannot make a map, found before any training."""


# Raised whenever this module's code changes what a bundle holds for the same config (its
# held-out metrics, its covariance): cached bundles made by older code are then not reused.
# 3: the segmenter's training labels resized on pixel centres (``resize_nearest``)
# 4: the shipped suites' maps cached under 3 by earlier code differ from what this code builds
#    under the same key (found from an empty cache at 933388c; the commit that changed it not traced)
BUILD_REVISION = 4


@dataclass
class Frames:
    """Every frame of the mapping drives, flattened: which drive, which index, pose, node, split."""

    drive: np.ndarray
    index: np.ndarray
    poses_map: np.ndarray
    node: np.ndarray
    train: np.ndarray  # bool


def _seed_all(seed: int, threads: int, device: str) -> None:
    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True, warn_only=device != "cpu")  # bit-exact on the CPU only
    cv2.setNumThreads(threads)


def _load_drives(paths: list[Path]) -> list[Drive]:
    drives = []
    for p in paths:
        d = open_drive(p)
        if d.poses_map is None:
            raise BuildError(f"{p}: a mapping drive needs poses (GNSS/INS or ground truth)")
        if len(d) < 10:
            raise BuildError(f"{p}: {len(d)} frames is too short to map")
        drives.append(d)
    first = drives[0].rig
    for d in drives[1:]:
        r = d.rig
        if (
            (r.width_px, r.height_px) != (first.width_px, first.height_px)
            or abs(r.fx_px - first.fx_px) > 1e-3 * first.fx_px
            or abs(r.baseline_m - first.baseline_m) > 1e-3
        ):
            raise BuildError(
                f"{d.root}: its camera ({r.width_px}x{r.height_px}, fx {r.fx_px:.1f}, b {r.baseline_m:.3f} m) "
                f"differs from {drives[0].root}'s; map one rig at a time"
            )
    _check_labelled(drives)
    return drives


def _check_labelled(drives: list[Drive], stereo: bool = True) -> None:
    """Read one image of each to fail on unreadable data now, not hours into training; the right
    camera's too where its frames will be matched (``stereo``: a mapping drive's)."""
    for d in drives:
        d.left_rgb(0)
        if stereo:
            d.right_rgb(len(d) - 1)
        if getattr(d, "gt_label_image", None) is None or d.gt_label_image(0) is None:
            raise BuildError(f"{d.root}: no class segmentation images to train the segmenter on")


def _load_segmenter_drives(paths: list[Path], conf: MapBuildConfig) -> list[Drive]:
    """Drives that only train the segmenter: any rig (the cameras a map will serve), no poses or
    right images needed."""
    if paths and ("labels" in conf.oracle or conf.segmenter_config is not None):
        how = "the labels oracle" if "labels" in conf.oracle else "a given segmenter"
        raise ConfigError(f"segmenter drives train the map's own segmenter, but this build uses {how}")
    drives = [open_drive(p) for p in paths]
    _check_labelled(drives, stereo=False)  # only left images and their labels are read
    return drives


def _frames(drives: list[Drive], conf: MapBuildConfig) -> tuple[Frames, object]:
    poses = np.concatenate([d.poses_map for d in drives])
    topo = build_topo_map(poses, TopoConfig(translation_m=conf.topo_translation_m, heading_deg=conf.topo_heading_deg))
    if len(topo) < 2:
        raise BuildError(
            f"the drives make {len(topo)} topological node(s); a map needs at least 2 "
            f"(drive further than {conf.topo_translation_m} m)"
        )
    node = topo.assign(poses).node
    rng = np.random.default_rng([conf.seed, 11])
    train = np.ones(len(poses), bool)
    for n in range(len(topo)):
        members = np.nonzero(node == n)[0]
        k = int(round(conf.heldout_share * len(members)))
        if len(members) >= 3 and k:
            train[rng.permutation(members)[:k]] = False
    drive = np.concatenate([np.full(len(d), i) for i, d in enumerate(drives)])
    index = np.concatenate([np.arange(len(d)) for d in drives])
    return Frames(drive, index, poses, node, train), topo


def _bar(items, desc: str, progress: bool, **kw):
    return tqdm(items, desc=desc, disable=not progress, unit=kw.pop("unit", "it"), leave=False, **kw)


def _export(model: nn.Module, example: torch.Tensor, path: Path, in_name: str, out_name: str) -> float:
    """ONNX export, then onnxruntime vs torch on the example: returns the max abs difference."""
    import onnxruntime as ort

    model.eval().cpu()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            (example,),
            str(path),
            input_names=[in_name],
            output_names=[out_name],
            opset_version=17,
            dynamic_axes={in_name: {0: "batch"}, out_name: {0: "batch"}},
            dynamo=False,
        )
    with torch.no_grad():
        want = model(example).numpy()
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {in_name: example.numpy()})[0]
    diff = float(np.max(np.abs(got - want)))
    # relative to the output's size: the segmenter's logits run to tens, and its input norm's
    # float32 sums round differently in the two runtimes
    limit = PARITY_TOL * max(1.0, float(np.max(np.abs(want))))
    if diff > limit:
        raise BuildError(f"{path.name}: onnxruntime differs from torch by {diff:.2e} (limit {limit:.2g})")
    return diff


def class_weights(labels: np.ndarray, num_classes: int, power: float, most: float) -> np.ndarray:
    """Per-class loss weights (num_classes,) float32: (pixel share)^-power, scaled so the mean
    pixel of ``labels`` weighs 1, then capped at ``most``; a class with no pixels weighs 0."""
    share = np.bincount(labels.ravel(), minlength=num_classes)[:num_classes] / labels.size
    present = share > 0
    w = np.zeros(num_classes)
    w[present] = share[present] ** -power
    w /= float((w * share).sum())
    return np.minimum(w, most).astype(np.float32)


def _train_segmenter(
    drives, frames: Frames, conf: MapBuildConfig, staging: Path, progress: bool, extra: list[Drive] = ()
) -> tuple[OnnxSegmenterConfig, dict]:
    """At most ``max_frames`` of the mapping drives' training frames, evenly spaced, and as many
    again of ``extra`` (segmenter drives): the map's own view is learnt as well as without them."""
    c = conf.segmenter
    h, w = c.input_hw

    def spread(pool: list) -> list:
        return [pool[k] for k in np.linspace(0, len(pool) - 1, min(c.max_frames, len(pool))).astype(int)]

    picked = spread([(drives[frames.drive[i]], int(frames.index[i])) for i in np.nonzero(frames.train)[0]])
    extra_picked = spread([(d, j) for d in extra for j in range(len(d))]) if extra else []
    picked += extra_picked
    images, labels = [], []
    for d, j in _bar(picked, "segmenter data", progress, unit="frame"):
        images.append(cv2.resize(d.left_rgb(j), (w, h), interpolation=cv2.INTER_AREA))
        labels.append(resize_nearest(d.gt_class_ids(j), w, h))
    images, labels = np.stack(images), np.stack(labels)
    weight = class_weights(labels, NUM_CLASSES, c.class_balance, c.class_weight_max)
    weight_t = _t(weight)  # once, not per batch
    net = SegNet(NUM_CLASSES, c.width, c.input_norm).to(_DEVICE)
    opt = torch.optim.Adam(net.parameters(), lr=c.lr)
    rng = np.random.default_rng([conf.seed, 21])
    mean, std = np.array(SEG_MEAN, np.float32), np.array(SEG_STD, np.float32)

    def tensor(batch: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(((batch.astype(np.float32) / 255.0 - mean) / std).transpose(0, 3, 1, 2).copy())  # CPU

    net.train()
    for _ in _bar(range(c.epochs), "segmenter", progress, unit="epoch"):
        order = rng.permutation(len(images))
        for start in range(0, len(order), c.batch_size):
            sel = order[start : start + c.batch_size]
            batch = np.stack([photometric(images[j], rng, c.photometric, labels[j]) for j in sel])
            target = labels[sel].astype(np.int64)
            if rng.random() < 0.5:
                batch, target = batch[:, :, ::-1], target[:, :, ::-1]
            loss = nn.functional.cross_entropy(
                net(tensor(batch).to(_DEVICE)), _t(target.copy()), weight=weight_t, reduction="sum"
            ) / float(target.size)
            opt.zero_grad()
            loss.backward()
            opt.step()
    diff = _export(net, tensor(images[:2]), staging / "segmenter.onnx", "image", "logits")
    names = SBEV_CLASSES.names
    seg_conf = OnnxSegmenterConfig(
        model_path=staging / "segmenter.onnx",
        input_size_hw=(h, w),
        mean=SEG_MEAN,
        std=SEG_STD,
        output="logits",
        label_set=None,
        label_names=names,
        mapping={"empty": None, **{n: n for n in names[1:]}},
        intra_op_threads=conf.threads,
    )
    return seg_conf, {
        "segmenter_onnx_max_abs_diff": diff,
        "segmenter_train_frames": int(len(images)),
        "segmenter_extra_frames": len(extra_picked),
        "segmenter_class_weights": {SBEV_CLASSES.names[k]: float(weight[k]) for k in np.nonzero(weight)[0]},
    }


def _external_segmenter(config_path: Path, staging: Path, threads: int) -> tuple[OnnxSegmenterConfig, dict]:
    """A user's own ONNX segmenter (config JSON as for ``sbev bev --segmenter``), copied into the bundle."""
    import shutil

    import onnxruntime as ort

    user = read_segmenter_config(config_path)
    shutil.copyfile(user.model_path, staging / "segmenter.onnx")
    conf = user.model_copy(update={"model_path": staging / "segmenter.onnx", "intra_op_threads": threads})
    session = ort.InferenceSession(str(staging / "segmenter.onnx"), providers=["CPUExecutionProvider"])

    def spec(values) -> list[dict]:
        return [
            {"name": v.name, "dtype": "float32", "shape": [d if isinstance(d, int) else -1 for d in v.shape]}
            for v in values
        ]

    return conf, {
        "file": "segmenter.onnx",
        "inputs": spec(session.get_inputs())[:1],
        "outputs": spec(session.get_outputs())[:1],
    }


def stereo_config(conf: MapBuildConfig) -> StereoConfig:
    """The stereo settings a map built with ``conf`` makes its S-BEVs with (and saves)."""
    return StereoConfig(image_scale=conf.stereo_scale)


def query_stereo_config(conf: MapBuildConfig) -> StereoConfig:
    """The stereo settings the map's queries are to use (saved with it)."""
    return stereo_config(conf).model_copy(update={"wls_min_confidence": conf.query_wls_min_confidence})


def _sbevs(drives, conf: MapBuildConfig, segmenter, progress: bool) -> np.ndarray:
    depth = "gt" if "depth" in conf.oracle else "stereo"
    stereo = stereo_config(conf)
    return np.concatenate(
        [drive_sbev_array(d, conf.bev, segmenter, depth, stereo, progress=progress)[0] for d in drives]
    )


def _augment(
    rasters: np.ndarray, conf: MapBuildConfig, rng: np.random.Generator, enabled: bool
) -> tuple[np.ndarray, np.ndarray]:
    a = conf.augment
    deltas = np.zeros((len(rasters), 3))
    if not enabled:
        return rasters, deltas
    out = np.empty_like(rasters)
    for i, r in enumerate(rasters):
        deltas[i] = random_delta(rng, a.rotate_deg, a.lateral_m, a.longitudinal_m)
        out[i] = warp_sbev(r, conf.bev, deltas[i])
    return out, deltas


def _members_by_node(frames: Frames, n_nodes: int) -> list[np.ndarray]:
    """Per node, the ids of its training frames."""
    return [np.nonzero(frames.train & (frames.node == n))[0] for n in range(n_nodes)]


def _balanced(members: list[np.ndarray], per_node: int, rng: np.random.Generator) -> np.ndarray:
    """The same number of training frames for every node (drawn with replacement)."""
    picks = [rng.choice(m, per_node, replace=len(m) < per_node) for m in members if len(m)]
    return rng.permutation(np.concatenate(picks))


def _same_node_partners(members: list[np.ndarray], nodes: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """For each node of ``nodes``, one of its training frames drawn at random (for a sample of
    that node it may be the sample itself: its augmented view still differs)."""
    return np.array([rng.choice(members[n]) for n in nodes], np.int64)


def _node_frame_averages(sbev, frames: Frames, nodes_map: np.ndarray, conf: MapBuildConfig) -> np.ndarray:
    """Per node, the pixel-wise average one-hot S-BEV of its training frames, each first moved
    into the node's own frame: (nodes, S, S, C) float16."""
    size = conf.bev.size_px
    out = np.zeros((len(nodes_map), size, size, NUM_CLASSES), np.float32)
    count = np.zeros(len(nodes_map))
    for i in np.nonzero(frames.train)[0]:
        n = frames.node[i]
        rel = se2_relative(nodes_map[n], frames.poses_map[i])
        in_node = warp_sbev(sbev[i], conf.bev, se2_inverse(rel))  # seen from the node's pose
        out[n] += np.eye(NUM_CLASSES, dtype=np.float32)[in_node]
        count[n] += 1
    return (out / np.maximum(count, 1)[:, None, None, None]).astype(np.float16)


def _keyframes(frames: Frames, conf: KeyframeConfig) -> np.ndarray:
    """Frame ids of the registration keyframes: training frames, in each drive's order, each at
    least ``spacing_m`` from the last one kept or turned ``spacing_deg`` from it (none when
    ``spacing_m`` is 0). Held-out frames never become one."""
    if conf.spacing_m <= 0:
        return np.zeros(0, np.int64)
    turn_rad = np.deg2rad(conf.spacing_deg) if conf.spacing_deg > 0 else np.inf
    keep: list[int] = []
    for d in np.unique(frames.drive):
        last = None
        for i in np.nonzero((frames.drive == d) & frames.train)[0]:
            p = frames.poses_map[i]
            if (
                last is None
                or np.hypot(*(p[:2] - frames.poses_map[last, :2])) >= conf.spacing_m
                or abs(angle_diff(p[2], frames.poses_map[last, 2])) >= turn_rad
            ):
                keep.append(int(i))
                last = i
    return np.array(keep, np.int64)


def _windows_from_dashes(
    conf: MapBuildConfig, keyframes: np.ndarray, poses_map: np.ndarray
) -> tuple[MapBuildConfig, dict]:
    """The config whose keyframe windows suit the dashes of the map's road (``KeyframeConfig.
    windows_from_dashes``), and the metrics that say what was measured."""
    kf_conf = conf.fine_pose.keyframes
    if not kf_conf.windows_from_dashes or len(keyframes) == 0:
        return conf, {}
    found = dash_period(keyframes, poses_map, conf.bev, SBEV_CLASSES.id_of("lane_marking"))
    if found is None:
        return conf, {PERIOD_KEY: None}
    widened = kf_conf.widened_for_dashes(found.period_m)
    fine = conf.fine_pose.model_copy(update={"keyframes": widened})
    metrics = {PERIOD_KEY: round(found.period_m, 3), PEAK_KEY: round(found.peak, 3)}
    return conf.model_copy(update={"fine_pose": fine}), metrics


def _train_autoencoder(
    sbev, frames: Frames, nodes_map: np.ndarray, average: np.ndarray, conf: MapBuildConfig, progress: bool
) -> AutoEncoder:
    """Paper III-C: reconstruct the node's average S-BEV (``base``), here seen from the sample's
    own pose relative to the node, so that the latent must carry that pose for the regressor;
    or the input itself (``avg`` ablation)."""
    c = conf.autoencoder
    size = conf.bev.size_px
    ae = AutoEncoder(NUM_CLASSES, size, c.width, c.latent_channels).to(_DEVICE)
    opt = torch.optim.Adam(ae.parameters(), lr=c.lr)
    rng = np.random.default_rng([conf.seed, 31])
    members = _members_by_node(frames, len(nodes_map))
    ae.train()
    for _ in _bar(range(c.epochs), "autoencoder", progress, unit="epoch"):
        order = _balanced(members, c.samples_per_node, rng)
        for start in range(0, len(order), c.batch_size):
            sel = order[start : start + c.batch_size]
            batch, delta = _augment(sbev[sel], conf, rng, conf.ablation != "aug")
            x = _t(one_hot(batch, NUM_CLASSES))
            if conf.ablation == "avg":
                target = x
            else:
                rel = se2_relative(nodes_map[frames.node[sel]], se2_compose(frames.poses_map[sel], delta))
                views = [
                    warp_sbev(average[n].astype(np.float32), conf.bev, r, cv2.INTER_LINEAR)
                    for n, r in zip(frames.node[sel], rel, strict=True)
                ]
                target = _t(np.stack(views).transpose(0, 3, 1, 2).copy())
            latent = ae.encoder(x)
            loss = nn.functional.mse_loss(ae.decoder(latent), nn.functional.avg_pool2d(target, 2))
            if c.contrastive_weight > 0:  # off: the paper's loss alone, and no more draws from rng
                partner = _same_node_partners(members, frames.node[sel], rng)
                view, _ = _augment(sbev[partner], conf, rng, conf.ablation != "aug")
                nodes = torch.from_numpy(frames.node[sel]).to(_DEVICE)
                loss = loss + c.contrastive_weight * node_contrastive(
                    latent, ae.encoder(_t(one_hot(view, NUM_CLASSES))), nodes, c.contrastive_temperature
                )
            opt.zero_grad()
            loss.backward()
            opt.step()
    ae.eval()
    return ae


def _embed(encoder: nn.Module, rasters: np.ndarray, batch: int = 64) -> np.ndarray:
    out = []
    with torch.no_grad():
        for start in range(0, len(rasters), batch):
            out.append(encoder(_t(one_hot(rasters[start : start + batch], NUM_CLASSES))).cpu().numpy())
    return np.concatenate(out).astype(np.float32)


def _neighbours(nodes_map: np.ndarray, conf: MapBuildConfig) -> list[np.ndarray]:
    d = np.linalg.norm(nodes_map[:, None, :2] - nodes_map[None, :, :2], axis=-1)
    a = np.abs(angle_diff(nodes_map[:, None, 2], nodes_map[None, :, 2]))
    near = (d <= 2.5 * conf.topo_translation_m) & (a <= np.deg2rad(conf.topo_heading_deg))
    np.fill_diagonal(near, False)
    return [np.nonzero(row)[0] for row in near]


def _targets(rel: np.ndarray, scale: float) -> np.ndarray:
    return np.stack([rel[:, 0] / scale, rel[:, 1] / scale, np.cos(rel[:, 2]), np.sin(rel[:, 2])], axis=1).astype(
        np.float32
    )


def _latent_pool(
    encoder, sbev, frames: Frames, conf: MapBuildConfig, rng: np.random.Generator, copies: int, progress: bool
):
    """Latents of every training frame and of ``copies`` augmented views of it, with the motion
    each view implies: the regressor then samples from this pool instead of re-encoding."""
    train = np.nonzero(frames.train)[0]
    frame_ids, deltas, latents = [], [], []
    for c in _bar(range(copies + 1), "latent pool", progress, unit="pass"):
        views, delta = _augment(sbev[train], conf, rng, c > 0)
        frame_ids.append(train)
        deltas.append(delta)
        latents.append(_embed(encoder, views))
    return np.concatenate(frame_ids), np.concatenate(deltas), np.concatenate(latents)


def _train_regressor(
    encoder, sbev, frames: Frames, nodes_map, conf: MapBuildConfig, scale: float, progress: bool
) -> Regressor:
    c = conf.regressor
    n_nodes = len(nodes_map)
    rng = np.random.default_rng([conf.seed, 41])
    augment = conf.ablation != "aug"
    pool_frame, pool_delta, pool_latent = _latent_pool(
        encoder, sbev, frames, conf, rng, c.pool_copies if augment else 0, progress
    )
    reg = Regressor(n_nodes, pool_latent.shape[1], c.hidden, c.dropout).to(_DEVICE)
    opt = torch.optim.Adam(reg.parameters(), lr=c.lr)
    neighbours = _neighbours(nodes_map, conf)
    by_node = [np.nonzero(frames.node[pool_frame] == n)[0] for n in range(n_nodes)]
    reg.train()
    for _ in _bar(range(c.epochs), "regressor", progress, unit="epoch"):
        # the same number of samples for every node, drawn from the pool
        order = rng.permutation(np.concatenate([rng.choice(m, c.samples_per_node) for m in by_node if len(m)]))
        for start in range(0, len(order), c.batch_size):
            sel = order[start : start + c.batch_size]
            label = frames.node[pool_frame[sel]].copy()
            if augment and c.off_by_one > 0:
                # off-by-one: the same view, labelled with a neighbouring node and its relative pose
                for j in np.nonzero(rng.random(len(sel)) < c.off_by_one)[0]:
                    if len(neighbours[label[j]]):
                        label[j] = rng.choice(neighbours[label[j]])
            pose = se2_compose(frames.poses_map[pool_frame[sel]], pool_delta[sel])  # the (virtually moved) vehicle
            rel = se2_relative(nodes_map[label], pose)
            hot = np.zeros((len(sel), n_nodes), np.float32)
            hot[np.arange(len(sel)), label] = 1.0
            x = _t(np.concatenate([hot, pool_latent[sel]], axis=1))
            loss = nn.functional.mse_loss(reg(x), _t(_targets(rel, scale)))
            opt.zero_grad()
            loss.backward()
            opt.step()
    reg.eval()
    return reg


def _evaluate(
    encoder, reg, index, row_to_node, sbev, frames: Frames, nodes_map, scale, average, keyframes, conf: MapBuildConfig
) -> tuple[dict, dict[str, np.ndarray]]:
    """Held-out frames through retrieval and each fine pose: metrics, and the measurement
    covariance of each fine pose (of frames matched to their node: a wrong node is an outlier
    the filter's gate rejects, not noise to average in)."""
    test = np.nonzero(~frames.train)[0]
    if not len(test):
        raise BuildError("no held-out frames: every node has fewer than 3 frames")
    emb = _embed(encoder, sbev[test])
    _, rows = index.search(emb, max(5, conf.fine_pose.candidates))
    rows_node = np.where(rows >= 0, row_to_node[np.maximum(rows, 0)], -1)
    pred_node = rows_node[:, 0]
    true_node = frames.node[test]
    n_nodes = len(nodes_map)

    def regress(nodes: np.ndarray, queries: np.ndarray) -> np.ndarray:
        hot = np.zeros((len(nodes), n_nodes), np.float32)
        hot[np.arange(len(nodes)), nodes] = 1.0
        with torch.no_grad():
            out = reg(_t(np.concatenate([hot, emb[queries]], axis=1))).cpu().numpy()
        return rel_pose_from_output(out, scale)

    everyone = np.arange(len(test))
    truth_rel = se2_relative(nodes_map[true_node], frames.poses_map[test])
    fine_regressor = regress(true_node, everyone)
    methods = {
        "regressor": (fine_regressor, pred_node, se2_compose(nodes_map[pred_node], regress(pred_node, everyone)))
    }
    if conf.fine_pose.method == "register":
        registrar = Registrar(average, conf.bev, SBEV_CLASSES.names, conf.fine_pose.search)
        fine = register_each(registrar, sbev[test], true_node, fine_regressor)  # seeded as the localizer is
        node, rel, _ = register_candidates(
            registrar, sbev[test], pred_node, rows_node, regress, conf.fine_pose.candidates
        )
        est = se2_compose(nodes_map[node], rel)
        topo = TopoMap(nodes_map, TopoConfig(translation_m=conf.topo_translation_m, heading_deg=conf.topo_heading_deg))
        if len(keyframes):  # the localizer's second step, as it runs without a prior
            # its keyframes as seen, not filled (sbev.keyframe_fill) as the localizer's are: the fill
            # came after maps were cached by this build's key, and these errors are the covariance's
            kf_poses = frames.poses_map[keyframes]
            refiner = KeyframeRefiner(
                sbev[keyframes],
                kf_poses,
                conf.bev,
                SBEV_CLASSES.names,
                conf.fine_pose.keyframes,
                relocalize_deg=conf.fine_pose.search.search_deg,
            )
            by_node = keyframes_by_node(topo, kf_poses)
            kf_est, kf_scores = relocalize_after_node_step(refiner, topo, by_node, sbev[test], est)
            est = np.where(np.isfinite(kf_scores)[:, None], kf_est, est)
            fine = fine_by_keyframes(refiner, by_node, sbev[test], nodes_map, true_node, fine)
        methods["register"] = (fine, topo.assign(est).node, est)
    metrics: dict = {"heldout_frames": int(len(test))}
    covariances = {}
    for name, (fine, node, est) in methods.items():
        err_vehicle = se2_relative(frames.poses_map[test], est)  # in the true vehicle frame: long, lat, theta
        right = node == true_node
        covariances[name] = np.cov(err_vehicle[right if right.sum() >= 3 else slice(None)].T) + np.diag(
            [1e-4, 1e-4, 1e-6]
        )
        suffix = "" if name == "regressor" else f"_{name}"
        metrics.update({
            f"node_accuracy{suffix}": float(np.mean(right)),
            f"mae_x_m{suffix}": float(np.mean(np.abs(fine[:, 0] - truth_rel[:, 0]))),
            f"mae_y_m{suffix}": float(np.mean(np.abs(fine[:, 1] - truth_rel[:, 1]))),
            f"mae_theta_deg{suffix}": float(np.rad2deg(np.mean(np.abs(angle_diff(fine[:, 2], truth_rel[:, 2]))))),
            f"raw_mae_long_m{suffix}": float(np.mean(np.abs(err_vehicle[:, 0]))),
            f"raw_mae_lat_m{suffix}": float(np.mean(np.abs(err_vehicle[:, 1]))),
            f"raw_mae_theta_deg{suffix}": float(np.rad2deg(np.mean(np.abs(err_vehicle[:, 2])))),
        })  # fmt: skip
    return metrics, covariances


def main(
    conf: MapBuildConfig,
    drive_paths: list[Path],
    out: Path,
    progress: bool = True,
    segmenter_drive_paths: list[Path] = (),
) -> dict:
    """Build a bundle; returns its metrics and timings. ``segmenter_drive_paths``: labelled drives
    (any rig) that only train the segmenter, e.g. a robot's when the map is driven by a car."""
    import faiss

    global _DEVICE
    if conf.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda: no CUDA device is visible to torch")
    _DEVICE = torch.device(conf.device)
    if conf.bev.size_px % 32:
        raise ConfigError(f"S-BEV size {conf.bev.size_px} must be divisible by 32 for the autoencoder")
    _seed_all(conf.seed, conf.threads, conf.device)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    drives = _load_drives([Path(p) for p in drive_paths])
    segmenter_drives = _load_segmenter_drives([Path(p) for p in segmenter_drive_paths], conf)
    frames, topo = _frames(drives, conf)
    nodes_map = topo.nodes_map
    scale = conf.topo_translation_m
    timings["check_s"] = time.perf_counter() - t0
    with tempfile.TemporaryDirectory(prefix="sbev-build-") as tmp:
        staging = Path(tmp) / "bundle"
        staging.mkdir()
        metrics: dict = {}
        t = time.perf_counter()
        seg_spec = None
        if "labels" in conf.oracle:
            segmenter = drives[0].label_segmenter()
            seg_conf = None
        elif conf.segmenter_config is not None:
            seg_conf, seg_spec = _external_segmenter(conf.segmenter_config, staging, conf.threads)
            segmenter = OnnxSegmenter(seg_conf)
        else:
            seg_conf, seg_metrics = _train_segmenter(drives, frames, conf, staging, progress, segmenter_drives)
            metrics.update(seg_metrics)
            segmenter = OnnxSegmenter(seg_conf)
        timings["segmenter_s"] = time.perf_counter() - t
        t = time.perf_counter()
        sbev = _sbevs(drives, conf, segmenter, progress)
        timings["sbev_s"] = time.perf_counter() - t
        t = time.perf_counter()
        average = _node_frame_averages(sbev, frames, nodes_map, conf)
        np.save(staging / "node_average.npy", average.argmax(axis=-1).astype(np.uint8), allow_pickle=False)
        kf = _keyframes(frames, conf.fine_pose.keyframes)
        conf, dash_metrics = _windows_from_dashes(conf, sbev[kf], frames.poses_map[kf])
        metrics.update(dash_metrics)
        if len(kf):
            np.save(staging / "keyframes.npy", sbev[kf].astype(np.uint8), allow_pickle=False)
            np.save(staging / "keyframe_poses.npy", frames.poses_map[kf].astype(np.float64), allow_pickle=False)
        ae = _train_autoencoder(sbev, frames, nodes_map, average, conf, progress)
        encoder = ae.encoder
        timings["autoencoder_s"] = time.perf_counter() - t
        t = time.perf_counter()
        rng = np.random.default_rng([conf.seed, 51])
        train = np.nonzero(frames.train)[0]
        index_rasters, index_nodes = [sbev[train]], [frames.node[train]]
        for _ in range(conf.augment.index_copies if conf.ablation != "aug" else 0):
            index_rasters.append(_augment(sbev[train], conf, rng, True)[0])
            index_nodes.append(frames.node[train])
        emb = _embed(encoder, np.concatenate(index_rasters))
        row_to_node = np.concatenate(index_nodes).astype(np.int64)
        index = faiss.index_factory(emb.shape[1], conf.faiss_index)
        if not index.is_trained:
            index.train(emb)
        index.add(emb)
        timings["index_s"] = time.perf_counter() - t
        t = time.perf_counter()
        reg = _train_regressor(encoder, sbev, frames, nodes_map, conf, scale, progress)
        timings["regressor_s"] = time.perf_counter() - t
        t = time.perf_counter()
        held, covs = _evaluate(
            encoder,
            reg,
            index,
            row_to_node,
            sbev,
            frames,
            nodes_map,
            scale,
            average.argmax(axis=-1).astype(np.uint8),
            kf,
            conf,
        )
        timings["evaluate_s"] = time.perf_counter() - t
        metrics.update(held)
        size = conf.bev.size_px
        metrics["encoder_onnx_max_abs_diff"] = _export(
            encoder,
            torch.from_numpy(one_hot(sbev[train[:2]], NUM_CLASSES)),
            staging / "encoder.onnx",
            "sbev_onehot",
            "embedding",
        )
        reg_example = torch.from_numpy(np.concatenate([np.eye(len(topo), dtype=np.float32)[:2], emb[:2]], axis=1))
        metrics["regressor_onnx_max_abs_diff"] = _export(
            reg, reg_example, staging / "regressor.onnx", "node_and_embedding", "pose"
        )
        faiss.write_index(index, str(staging / "index.faiss"))
        np.save(staging / "row_to_node.npy", row_to_node, allow_pickle=False)
        timings["total_s"] = time.perf_counter() - t0
        d = emb.shape[1]
        manifest = {
            "map_id": str(uuid.uuid5(uuid.NAMESPACE_URL, f"sbev:{conf.seed}:{nodes_map.round(3).tolist()}")),
            "map_version": 1,
            "created_utc": dt.datetime.now(dt.UTC).replace(microsecond=0).isoformat(),
            "bev_spec": conf.bev.model_dump(),
            "class_names": list(SBEV_CLASSES.names),
            "topo": {"translation_m": conf.topo_translation_m, "heading_deg": conf.topo_heading_deg},
            "nodes": [
                {"id": i, "x": float(x), "y": float(y), "theta": float(th)} for i, (x, y, th) in enumerate(nodes_map)
            ],
            "embedding_dim": int(d),
            "faiss_index": "index.faiss",
            "faiss_rows": int(index.ntotal),
            "faiss_row_to_node": "row_to_node.npy",
            "node_average": "node_average.npy",
            "keyframes": "keyframes.npy" if len(kf) else None,
            "keyframe_poses": "keyframe_poses.npy" if len(kf) else None,
            "encoder": {
                "file": "encoder.onnx",
                "inputs": [{"name": "sbev_onehot", "dtype": "float32", "shape": [-1, NUM_CLASSES, size, size]}],
                "outputs": [{"name": "embedding", "dtype": "float32", "shape": [-1, d]}],
            },
            "regressor": {
                "file": "regressor.onnx",
                "inputs": [{"name": "node_and_embedding", "dtype": "float32", "shape": [-1, len(topo) + d]}],
                "outputs": [{"name": "pose", "dtype": "float32", "shape": [-1, 4]}],
            },
            "segmenter": None,
            "segmenter_config": None,
            "measurement_covariance": covs["regressor"].tolist(),
            "fine_pose": json.loads(conf.fine_pose.model_dump_json()),
            "fine_pose_covariance": {k: v.tolist() for k, v in covs.items() if k != "regressor"},
            "stereo": stereo_config(conf).model_dump(),
            "query_stereo": query_stereo_config(conf).model_dump(),
            "training": {
                **json.loads(conf.model_dump_json()),
                "pose_scale_m": scale,
                "covariance_frame": "vehicle (long, lat, theta)",
                "drives": [str(p) for p in drive_paths],
                "segmenter_drives": [str(p) for p in segmenter_drive_paths],
                "rig": drives[0].rig.model_dump(),
                "software": software(),
            },
            "metrics": metrics,
            "timings_s": timings,
        }
        if seg_conf is not None:
            manifest["segmenter"] = seg_spec or {
                "file": "segmenter.onnx",
                "inputs": [{"name": "image", "dtype": "float32", "shape": [-1, 3, -1, -1]}],
                "outputs": [{"name": "logits", "dtype": "float32", "shape": [-1, NUM_CLASSES, -1, -1]}],
            }
            manifest["segmenter_config"] = {**json.loads(seg_conf.model_dump_json()), "model_path": "segmenter.onnx"}
        write_bundle(staging, manifest, out)
    return {"metrics": metrics, "timings_s": timings, "nodes": len(topo), "frames": int(len(frames.node))}


def split_frames(drive_paths: list[Path], conf: MapBuildConfig) -> Frames:
    """The build's frame table (nodes and the 80/20 split) for a bundle's drives, recomputed."""
    drives = [open_drive(p) for p in drive_paths]
    if any(d.poses_map is None for d in drives):
        raise DatasetError("drives without poses", drive_paths[0])
    return _frames(drives, conf)[0]
