"""Segmenters: turn a left image (or a ground-truth label image) into an S-BEV class-id map.

Two kinds serve the same interface: :class:`LabelImageSegmenter` decodes colour-coded label
images (vKITTI2 ``classSegmentation`` through the scene's ``colors.txt``), :class:`OnnxSegmenter`
runs any exported model whose normalisation and output-to-class mapping come from its config.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Protocol

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from sbev.camera import resize_nearest
from sbev.errors import SegmentationError
from sbev.io import read_json_object
from sbev.labels import LABEL_SETS, SBEV_CLASSES, VKITTI2_TO_SBEV, ClassTable, lookup_table


class Segmenter(Protocol):
    """``input_kind`` says what ``segment`` consumes: the left RGB image or a label image."""

    input_kind: Literal["rgb", "label_image"]

    def segment(self, image: np.ndarray) -> np.ndarray:
        """HxW uint8 S-BEV class ids (0 = dropped) for an HxWx3 uint8 image."""
        ...


def _pack_rgb(image: np.ndarray) -> np.ndarray:
    img = image.astype(np.uint32)
    return (img[..., 0] << 16) | (img[..., 1] << 8) | img[..., 2]


class LabelImageSegmenter:
    """Decodes colour label images: each category's colour maps to its S-BEV class."""

    input_kind: Literal["rgb", "label_image"] = "label_image"

    def __init__(
        self,
        categories: list[tuple[str, tuple[int, int, int]]],
        mapping: dict[str, str | None] | None = None,
        table: ClassTable = SBEV_CLASSES,
    ):
        if not categories:
            raise SegmentationError("label image segmenter needs at least one category")
        names = [name for name, _ in categories]
        lut = lookup_table(names, mapping or VKITTI2_TO_SBEV, table)
        keys = np.array([(r << 16) | (g << 8) | b for _, (r, g, b) in categories], dtype=np.uint32)
        if len(np.unique(keys)) != len(keys):
            raise SegmentationError("two categories share one colour")
        order = np.argsort(keys)
        self._keys = keys[order]
        self._ids = lut[: len(names)][order]
        self.categories = categories
        self.table = table

    def segment(self, image: np.ndarray) -> np.ndarray:
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise SegmentationError(f"label image must be HxWx3 uint8, got {image.shape} {image.dtype}")
        packed = _pack_rgb(image)
        pos = np.clip(np.searchsorted(self._keys, packed), 0, len(self._keys) - 1)
        known = self._keys[pos] == packed
        if not known.all():
            bad = packed[~known][0]
            raise SegmentationError(
                f"{int((~known).sum())} pixels have colours not in colors.txt, e.g. "
                f"({bad >> 16}, {(bad >> 8) & 255}, {bad & 255})"
            )
        return self._ids[pos]


class OnnxSegmenterConfig(BaseModel):
    """How to feed an exported segmentation model and read its output."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    model_path: Path
    input_name: str | None = None
    input_size_hw: tuple[int, int] | None = Field(None, description="resize to this before inference")
    channel_order: Literal["rgb", "bgr"] = "rgb"
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    output: Literal["logits", "labels"] = "logits"
    label_set: str | None = Field("cityscapes", description="built-in label set, or None with label_names")
    label_names: tuple[str, ...] | None = None
    mapping: dict[str, str | None] | None = None
    intra_op_threads: int = Field(1, ge=1)

    @model_validator(mode="after")
    def _labels_named(self) -> OnnxSegmenterConfig:
        if self.label_names is None and self.label_set is None:
            raise ValueError("give label_set or label_names")
        if self.label_names is None and self.label_set not in LABEL_SETS:
            raise ValueError(f"unknown label_set {self.label_set!r}; built-in: {sorted(LABEL_SETS)}")
        if self.label_names is None and LABEL_SETS[self.label_set][0] is None:
            raise ValueError(f"label_set {self.label_set!r} has no fixed id order; give label_names")
        if any(s <= 0 for s in self.std):
            raise ValueError("std must be positive")
        return self


def read_segmenter_config(path: Path, **overrides) -> OnnxSegmenterConfig:
    """An :class:`OnnxSegmenterConfig` from a JSON file; a relative ``model_path`` is relative to it."""
    path = Path(path)
    raw = read_json_object(path, "segmenter config", SegmentationError)
    model = Path(raw.get("model_path", ""))
    raw["model_path"] = model if model.is_absolute() else path.parent / model
    if not Path(raw["model_path"]).is_file():
        raise SegmentationError(f"{path}: segmenter model {raw['model_path']} not found")
    return OnnxSegmenterConfig.model_validate({**raw, **overrides})


class OnnxSegmenter:
    """Runs an ONNX segmentation model and maps its classes to S-BEV ids."""

    input_kind: Literal["rgb", "label_image"] = "rgb"

    def __init__(self, config: OnnxSegmenterConfig, table: ClassTable = SBEV_CLASSES):
        import onnxruntime as ort  # imported here so the label path needs no runtime

        if not Path(config.model_path).is_file():
            raise SegmentationError(f"segmenter model not found: {config.model_path}")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = config.intra_op_threads
        opts.inter_op_num_threads = 1
        try:
            self._session = ort.InferenceSession(str(config.model_path), opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own untyped errors
            raise SegmentationError(f"cannot load segmenter {config.model_path}: {exc}") from None
        inputs = self._session.get_inputs()
        self._input = config.input_name or inputs[0].name
        if self._input not in [i.name for i in inputs]:
            raise SegmentationError(f"segmenter has no input {self._input!r}; inputs: {[i.name for i in inputs]}")
        if config.label_names is not None:
            names = config.label_names
            mapping = config.mapping or {}
        else:
            names, builtin = LABEL_SETS[config.label_set]
            mapping = {**builtin, **(config.mapping or {})}
        self._lut = lookup_table(list(names), mapping, table)
        self._num_source = len(names)
        self.config = config
        self.table = table

    def segment(self, image: np.ndarray) -> np.ndarray:
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise SegmentationError(f"segmenter input must be HxWx3 uint8 RGB, got {image.shape} {image.dtype}")
        c = self.config
        h, w = image.shape[:2]
        x = image[..., ::-1] if c.channel_order == "bgr" else image
        if c.input_size_hw is not None:
            x = cv2.resize(
                np.ascontiguousarray(x), (c.input_size_hw[1], c.input_size_hw[0]), interpolation=cv2.INTER_AREA
            )
        x = (x.astype(np.float32) / 255.0 - np.array(c.mean, np.float32)) / np.array(c.std, np.float32)
        x = np.ascontiguousarray(x.transpose(2, 0, 1)[None])
        try:
            out = self._session.run(None, {self._input: x})[0]
        except Exception as exc:
            raise SegmentationError(f"segmenter inference failed: {exc}") from None
        if c.output == "logits":
            if out.ndim != 4 or out.shape[1] != self._num_source:
                raise SegmentationError(f"segmenter output {out.shape}: expected (1, {self._num_source}, H, W) logits")
            labels = out[0].argmax(axis=0)
        else:
            labels = out.reshape(out.shape[-2:])
        labels = labels.astype(np.int64)
        if labels.min() < 0 or labels.max() >= self._num_source:
            raise SegmentationError(f"segmenter produced class ids outside 0..{self._num_source - 1}")
        ids = self._lut[labels]
        if ids.shape != (h, w):
            ids = resize_nearest(ids, w, h)
        return ids
