"""Map-building configuration: typed, with named presets; the resolved config goes into the bundle."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from sbev.bev import BevSpec
from sbev.register import FinePoseConfig

Range = tuple[float, float]


class PhotometricConf(BaseModel):
    """The segmenter's image augmentation (models.augment.photometric): ranges drawn uniformly."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    gamma: Range = (0.6, 1.6)
    contrast: Range = (0.6, 1.3)
    channel_gain: Range = Field((0.6, 1.4), description="per channel: white balance")
    exposure: Range = (0.4, 1.3)
    low_light_p: float = Field(0.3, ge=0.0, le=1.0)
    low_light_gain: Range = (0.04, 0.25)
    beam_gain: Range = Field((0.0, 0.6), description="extra gain at the bottom centre of a dim image")
    haze_p: float = Field(0.25, ge=0.0, le=1.0)
    haze: Range = Field((0.3, 0.9), description="blend weight at the top of the image")
    haze_level: Range = (0.6, 0.9)
    blur_p: float = Field(0.3, ge=0.0, le=1.0)
    noise_sigma: float = Field(0.04, ge=0.0, description="at most, on a 0..1 image")
    # A low sun lights each surface by how it faces it: the segmenter trained on one clear drive
    # took sunlit facades for poles and shaded road for nothing (KITTI 00 sunset at its corner:
    # 43 % of pixels right, morning there 79 %). A global gain cannot teach that; a gain per
    # labelled class (surface_p) and a smooth field across the image (shade_p) can, without
    # rendering any weather of the suites (KITTI 00 suite's drives, every 25th frame, 18 epochs:
    # sunset pixel accuracy 0.73 -> 0.86 with both, 0.85 with the class gain alone). Both off by
    # default: from the highway's other lane in fog their S-BEVs register ahead of the truth and
    # the filter follows (both: 11 % of that drive's road labelled static_other, node accuracy
    # 99.0 -> 77.7 %, fused longitudinal 0.17 -> 8.46 m; the class gain alone: 96.6 %, 0.86 m;
    # docs/experiments.md, "Segmenter lighting augmentation").
    surface_p: float = Field(0.0, ge=0.0, le=1.0, description="chance an image's classes get a gain each")
    surface_gain: Range = Field((0.4, 1.8), description="that gain (times a tint per channel in 0.85..1.15)")
    shade_p: float = Field(0.0, ge=0.0, le=1.0)
    shade_gain: Range = Field(
        (0.35, 1.6), description="gains at the knots of a coarse 3 x 5 grid, smoothly interpolated across the image"
    )


class SegmenterConf(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    input_hw: tuple[int, int] = (96, 320)
    width: int = Field(16, ge=4)
    epochs: int = Field(
        12,
        ge=1,
        description="the augmentation is strong: 8 left clear weather under-fitted; with the lighting gains 12 did "
        "(sunset pixel accuracy 0.84, 18: 0.86)",
    )
    batch_size: int = 8
    lr: float = 2e-3
    max_frames: int = Field(600, ge=1, description="at most this many training frames, evenly spaced")
    input_norm: bool = Field(
        True, description="normalise each image's channels in the network: exposure and white balance"
    )
    photometric: PhotometricConf = PhotometricConf()
    # Thin landmarks are a few pixels of each image: with every pixel weighed alike the highway's
    # segmenter never predicted a pole, a bush or a sign (IoU 0 on every drive), so the S-BEVs
    # had none of the landmarks that tell repeating stretches apart
    class_balance: float = Field(
        0.5,
        ge=0.0,
        le=1.0,
        description="weigh each class's pixels by (its pixel share)^-class_balance in the loss "
        "(0: every pixel alike; 0.5: inverse square root)",
    )
    class_weight_max: float = Field(
        10.0, ge=1.0, description="no class weighs more than this many times the mean pixel"
    )


class AutoencoderConf(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    width: int = Field(12, ge=4)
    latent_channels: int = Field(8, ge=1)
    epochs: int = Field(16, ge=1)
    samples_per_node: int = Field(16, ge=1, description="per epoch: the same number for every node")
    batch_size: int = 32
    lr: float = 2e-3
    # the paper's future work for the other lane: pull two augmented views of a node together in
    # the latent and push other nodes away (models.losses.node_contrastive); 0 = off, the paper's loss
    contrastive_weight: float = Field(0.0, ge=0.0, description="weight of the node-contrastive term (0: off)")
    contrastive_temperature: float = Field(0.1, gt=0.0)


class RegressorConf(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    hidden: int = 256
    dropout: float = Field(0.2, ge=0.0, lt=1.0)
    epochs: int = Field(200, ge=1)
    samples_per_node: int = 32
    batch_size: int = 64
    lr: float = 2e-3
    off_by_one: float = Field(0.3, ge=0.0, le=1.0, description="share of samples labelled with a neighbouring node")
    pool_copies: int = Field(3, ge=0, description="augmented views of each training frame encoded for the regressor")


class AugmentConf(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    rotate_deg: float = 3.0
    lateral_m: float = 1.0
    longitudinal_m: float = 1.5
    index_copies: int = Field(2, ge=0, description="augmented copies of each training frame in the index")


class MapBuildConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    preset: str = "demo"
    ablation: Literal["base", "avg", "aug"] = "base"
    seed: int = 0
    device: Literal["cpu", "cuda"] = "cpu"
    bev: BevSpec = BevSpec(size_px=192, m_per_px=0.2)
    topo_translation_m: float = 20.0
    topo_heading_deg: float = 30.0
    heldout_share: float = Field(0.2, ge=0.0, lt=1.0, description="per node, held out of training (paper: 20 %)")
    oracle: tuple[Literal["labels", "depth"], ...] = ()
    segmenter_config: Path | None = Field(
        None, description="an external ONNX segmenter's config instead of training one"
    )
    stereo_scale: float = Field(1.0, gt=0.0, le=1.0)
    # Queries only: the map's S-BEVs keep every pixel (the 0.5 cut on map and queries both localized no
    # better). With queries cut at 0.5 the demo's robot read 92.3 -> 95.7 % and the highway's rain
    # 98.9 -> 99.6 %, KITTI 00 held 99.0 % or more; the regressor fine pose, trained on uncut S-BEVs,
    # falls with it (docs/experiments.md, "Query-side stereo"): 0 for a map served with the regressor
    query_wls_min_confidence: float = Field(
        0.5,
        ge=0.0,
        le=1.0,
        description="the stereo's WLS confidence cut on query frames (the map's frames keep every pixel)",
    )
    faiss_index: str = Field("Flat", description="faiss.index_factory string: Flat, HNSW32, IVF64,Flat ...")
    segmenter: SegmenterConf = SegmenterConf()
    autoencoder: AutoencoderConf = AutoencoderConf()
    regressor: RegressorConf = RegressorConf()
    augment: AugmentConf = AugmentConf()
    fine_pose: FinePoseConfig = Field(
        FinePoseConfig(),
        description="the measurements' fine pose: registration seeded by the regressor, or the regressor",
    )
    threads: int = Field(2, ge=1)


PRESETS: dict[str, dict] = {
    # tests: a small raster, short training, minutes on two cores
    "tiny": dict(
        bev=BevSpec(size_px=64, m_per_px=0.5, frames_accumulated=3),
        topo_translation_m=10.0,
        segmenter=SegmenterConf(input_hw=(48, 160), width=8, epochs=8, max_frames=100),
        autoencoder=AutoencoderConf(width=8, latent_channels=16, epochs=30, samples_per_node=16),
        regressor=RegressorConf(hidden=128, epochs=200, samples_per_node=32),
        augment=AugmentConf(index_copies=1),
    ),
    # a 1 km route in at most 15 minutes on two cores: 192 px at 0.2 m covers 38 m, like the paper's 35 m
    "demo": dict(bev=BevSpec(size_px=192, m_per_px=0.2)),
    # the paper's sizes
    "paper": dict(
        bev=BevSpec(size_px=352, m_per_px=0.1),
        autoencoder=AutoencoderConf(width=32, latent_channels=8, epochs=30, samples_per_node=32),
        regressor=RegressorConf(epochs=300),
        segmenter=SegmenterConf(input_hw=(192, 624), width=24, max_frames=2000),
    ),
}


def _merged(base: dict, over: dict) -> dict:
    """``over`` on ``base``, section by section at every depth."""
    out = dict(base)
    for key, value in over.items():
        out[key] = _merged(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def resolve(preset: str, build: dict | None = None, **overrides) -> MapBuildConfig:
    """The preset's config with ``build`` (a suite's "build" section, or ``sbev map build
    --build``'s file: MapBuildConfig fields) merged into it at every depth, so a nested section
    changes the keys it names and keeps the preset's (or the default's) others, then
    ``overrides`` set whole."""
    if preset not in PRESETS:
        from sbev.errors import ConfigError

        raise ConfigError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    merged = dict(build or {})
    for key, value in merged.items():
        field = MapBuildConfig.model_fields.get(key)
        base = PRESETS[preset].get(key, None if field is None else field.default)
        if isinstance(value, dict) and base is not None and hasattr(base, "model_dump"):
            merged[key] = _merged(base.model_dump(), value)
    return MapBuildConfig.model_validate({**PRESETS[preset], "preset": preset, **merged, **overrides})
