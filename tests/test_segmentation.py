import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from sbev.errors import SegmentationError
from sbev.labels import CITYSCAPES_NAMES, SBEV_CLASSES
from sbev.segmentation import LabelImageSegmenter, OnnxSegmenter, OnnxSegmenterConfig


def test_label_image_segmenter_decodes_colours():
    seg = LabelImageSegmenter([("Road", (100, 60, 100)), ("Car", (255, 127, 80)), ("Tree", (0, 199, 0))])
    img = np.array([[[100, 60, 100], [255, 127, 80], [0, 199, 0]]], dtype=np.uint8)
    assert list(seg.segment(img)[0]) == [SBEV_CLASSES.id_of("road"), 0, SBEV_CLASSES.id_of("tree")]
    img[0, 0] = (1, 2, 3)
    with pytest.raises(SegmentationError, match=r"not in colors.txt, e.g. \(1, 2, 3\)"):
        seg.segment(img)
    with pytest.raises(SegmentationError, match="share one colour"):
        LabelImageSegmenter([("Road", (1, 1, 1)), ("Tree", (1, 1, 1))])


def conv_segmenter(path, weights: np.ndarray, output_name="logits"):
    """A 1x1 convolution as a 'segmentation network': logits = W @ normalised rgb."""
    c = weights.shape[0]
    w = numpy_helper.from_array(weights.reshape(c, 3, 1, 1).astype(np.float32), "W")
    node = helper.make_node("Conv", ["image", "W"], [output_name])
    graph = helper.make_graph(
        [node],
        "seg",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, None, None])],
        [helper.make_tensor_value_info(output_name, TensorProto.FLOAT, [1, c, None, None])],
        initializer=[w],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, path)
    return path


def test_onnx_segmenter_maps_model_classes(tmp_path):
    # 19 Cityscapes logits; only 'road' (0) follows red, 'car' (13) follows green, 'building' (2) blue
    weights = np.zeros((19, 3))
    weights[CITYSCAPES_NAMES.index("road"), 0] = 1.0
    weights[CITYSCAPES_NAMES.index("car"), 1] = 1.0
    weights[CITYSCAPES_NAMES.index("building"), 2] = 1.0
    path = conv_segmenter(tmp_path / "seg.onnx", weights)
    seg = OnnxSegmenter(OnnxSegmenterConfig(model_path=path, mean=(0, 0, 0), std=(1, 1, 1)))
    img = np.zeros((4, 6, 3), np.uint8)
    img[:, :2] = (255, 0, 0)
    img[:, 2:4] = (0, 255, 0)
    img[:, 4:] = (0, 0, 255)
    ids = seg.segment(img)
    assert ids.shape == (4, 6)
    assert set(ids[:, :2].ravel()) == {SBEV_CLASSES.id_of("road")}
    assert set(ids[:, 2:4].ravel()) == {0}  # car: dynamic, dropped
    assert set(ids[:, 4:].ravel()) == {SBEV_CLASSES.id_of("building")}
    # BGR models see channels swapped; resized inference comes back at the input size
    bgr = OnnxSegmenter(
        OnnxSegmenterConfig(model_path=path, mean=(0, 0, 0), std=(1, 1, 1), channel_order="bgr", input_size_hw=(2, 3))
    )
    out = bgr.segment(img)
    assert out.shape == (4, 6)
    assert set(out[:, :2].ravel()) == {SBEV_CLASSES.id_of("building")}


def test_onnx_segmenter_resized_keeps_boundaries_in_place(tmp_path):
    # run at 320 columns on a 621-column image (the car rig at half resolution), a red | blue
    # boundary comes back where it was: on pixel centres within a pixel, on average within a
    # fifth (OpenCV's INTER_NEAREST put it half a pixel right, and a pixel with the training labels)
    weights = np.zeros((19, 3))
    weights[CITYSCAPES_NAMES.index("road"), 0] = 1.0
    weights[CITYSCAPES_NAMES.index("building"), 2] = 1.0
    path = conv_segmenter(tmp_path / "seg.onnx", weights)
    seg = OnnxSegmenter(OnnxSegmenterConfig(model_path=path, mean=(0, 0, 0), std=(1, 1, 1), input_size_hw=(4, 320)))
    offsets = []
    for boundary in range(100, 160):
        img = np.zeros((8, 621, 3), np.uint8)
        img[:, :boundary] = (255, 0, 0)
        img[:, boundary:] = (0, 0, 255)
        ids = seg.segment(img)
        assert (ids == ids[:1]).all()  # rows alike
        offsets.append(int(np.argmax(ids[0] != SBEV_CLASSES.id_of("road"))) - boundary)
    assert max(map(abs, offsets)) <= 1
    assert abs(np.mean(offsets)) < 0.2


def test_onnx_segmenter_with_custom_label_names(tmp_path):
    path = conv_segmenter(tmp_path / "seg.onnx", np.array([[1.0, 0, 0], [0, 1.0, 0]]))
    cfg = OnnxSegmenterConfig(
        model_path=path,
        mean=(0, 0, 0),
        std=(1, 1, 1),
        label_set=None,
        label_names=("asphalt", "hedge"),
        mapping={"asphalt": "road", "hedge": "vegetation"},
    )
    ids = OnnxSegmenter(cfg).segment(np.full((2, 2, 3), (0, 200, 0), np.uint8))
    assert (ids == SBEV_CLASSES.id_of("vegetation")).all()


def test_onnx_segmenter_errors(tmp_path):
    with pytest.raises(SegmentationError, match="not found"):
        OnnxSegmenter(OnnxSegmenterConfig(model_path=tmp_path / "none.onnx"))
    path = conv_segmenter(tmp_path / "seg.onnx", np.eye(3))  # 3 logits but Cityscapes has 19
    seg = OnnxSegmenter(OnnxSegmenterConfig(model_path=path))
    with pytest.raises(SegmentationError, match=r"expected \(1, 19, H, W\)"):
        seg.segment(np.zeros((2, 2, 3), np.uint8))
    with pytest.raises(SegmentationError, match="uint8"):
        seg.segment(np.zeros((2, 2), np.uint8))
    with pytest.raises(ValueError, match="label_names"):
        OnnxSegmenterConfig(model_path=path, label_set="vkitti2")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(SegmentationError, match="cannot load"):
        OnnxSegmenter(OnnxSegmenterConfig(model_path=tmp_path / "junk.onnx"))
