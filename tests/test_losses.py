"""The node-contrastive term and the autoencoder training that uses it."""

import math

import numpy as np
import pytest
import torch

from models import build as build_mod
from models.config import resolve
from models.losses import node_contrastive


def test_views_of_their_own_nodes_cost_less_than_swapped_ones():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(6, 12, generator=g)
    b = a + 0.05 * torch.randn(6, 12, generator=g)
    nodes = torch.arange(6)
    aligned = node_contrastive(a, b, nodes, 0.1)
    swapped = node_contrastive(a, b.roll(1, dims=0), nodes, 0.1)
    assert aligned < 0.1 < swapped


def test_every_view_of_the_same_node_counts_as_a_positive():
    a = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    b = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    t = 0.5
    # row 0 and row 1 alike: similarities (1, 0) / t
    one_node = node_contrastive(a, b, torch.tensor([3, 3]), t)
    assert one_node.item() == pytest.approx(0.0, abs=1e-6)  # all the mass is on positives
    two_nodes = node_contrastive(a, b, torch.tensor([3, 4]), t)
    p0 = math.exp(2.0) / (math.exp(2.0) + 1.0)
    assert two_nodes.item() == pytest.approx(-(math.log(p0) + math.log(1 - p0)) / 2, rel=1e-5)


def test_bad_shapes_and_temperatures_are_refused():
    z = torch.zeros(3, 4)
    with pytest.raises(ValueError, match="views"):
        node_contrastive(z, torch.zeros(2, 4), torch.arange(3), 0.1)
    with pytest.raises(ValueError, match="temperature"):
        node_contrastive(z, z, torch.arange(3), 0.0)


def _toy_nodes(n_nodes=4, per_node=12, size=64, seed=0):
    """Frames of ``n_nodes`` places, each a block of its own class at its own spot, seen from
    poses scattered a metre around the node."""
    rng = np.random.default_rng(seed)
    nodes_map = np.array([[20.0 * k, 0.0, 0.0] for k in range(n_nodes)])
    rasters, node, poses = [], [], []
    for k in range(n_nodes):
        for _ in range(per_node):
            r = np.zeros((size, size), np.uint8)
            r[8 + 10 * k : 20 + 10 * k, 10:50] = 1 + k % 3
            r[rng.random((size, size)) < 0.05] = 4
            rasters.append(r)
            node.append(k)
            poses.append(nodes_map[k] + [rng.uniform(-1, 1), rng.uniform(-1, 1), 0.0])
    n = len(rasters)
    frames = build_mod.Frames(
        drive=np.zeros(n, np.int64),
        index=np.arange(n),
        poses_map=np.array(poses),
        node=np.array(node),
        train=np.ones(n, bool),
    )
    return np.stack(rasters), frames, nodes_map


def _separation(conf, rasters, frames, nodes_map):
    build_mod._seed_all(conf.seed, 1, "cpu")
    average = build_mod._node_frame_averages(rasters, frames, nodes_map, conf)
    ae = build_mod._train_autoencoder(rasters, frames, nodes_map, average, conf, progress=False)
    z = torch.nn.functional.normalize(torch.from_numpy(build_mod._embed(ae.encoder, rasters)), dim=1)
    cos = (z @ z.T).numpy()
    same = frames.node[:, None] == frames.node[None, :]
    return cos[same & ~np.eye(len(z), dtype=bool)].mean() - cos[~same].mean()


def test_the_contrastive_term_separates_nodes_in_the_latent():
    rasters, frames, nodes_map = _toy_nodes()
    ae = dict(width=8, latent_channels=4, epochs=10, samples_per_node=8, batch_size=16)
    plain = resolve("tiny", autoencoder=ae)
    contrastive = resolve("tiny", autoencoder={**ae, "contrastive_weight": 1.0})
    assert _separation(contrastive, rasters, frames, nodes_map) > _separation(plain, rasters, frames, nodes_map) + 0.3
