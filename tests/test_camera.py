from pathlib import Path

import numpy as np
import pytest

from sbev.camera import (
    RIG_PRESETS,
    CameraMount,
    read_kitti_calib,
    read_vkitti2_extrinsics,
    read_vkitti2_intrinsics,
    resize_nearest,
)
from sbev.errors import CameraError, DatasetError

KITTI00_CALIB = (Path(__file__).parent / "data" / "kitti00_calib.txt").read_text()  # real KITTI 00 calib


def test_optical_axis_points_forward_and_pitch_looks_down():
    t = CameraMount(height_m=1.5).vehicle_from_camera()
    assert np.allclose(t[:3, 2], [1, 0, 0])  # optical z -> vehicle forward
    assert np.allclose(t[:3, 0], [0, -1, 0])  # image right -> vehicle right (-y)
    assert np.allclose(t[:3, 3], [0, 0, 1.5])
    down = CameraMount(pitch_rad=0.2).vehicle_from_camera()
    assert down[2, 2] == pytest.approx(-np.sin(0.2))  # the optical axis dips below the horizon
    left = CameraMount(yaw_rad=0.3).vehicle_from_camera()
    assert left[1, 2] == pytest.approx(np.sin(0.3))


def test_kitti_calib(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text(KITTI00_CALIB)
    rig = read_kitti_calib(path)
    assert rig.fx_px == pytest.approx(718.856)
    assert rig.baseline_m == pytest.approx(386.1448 / 718.856)
    colour = read_kitti_calib(path, cameras=(2, 3))
    assert colour.baseline_m == pytest.approx((45.38225 + 337.2877) / 718.856)


def test_kitti_calib_errors_name_file_and_line(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text(KITTI00_CALIB.replace("P1: 7.188560000000e+02 ", "P1: "))
    with pytest.raises(DatasetError, match=r"calib.txt:2: P1: expected 12 numbers, found 11"):
        read_kitti_calib(path)
    with pytest.raises(DatasetError, match="file not found"):
        read_kitti_calib(tmp_path / "missing.txt")


def test_vkitti2_readers(tmp_path):
    intr = tmp_path / "intrinsic.txt"
    intr.write_text(
        "frame cameraID K[0,0] K[1,1] K[0,2] K[1,2]\n0 0 725.0087 725.0087 620.5 187\n0 1 725.0087 725.0087 620.5 187\n"
    )
    k = read_vkitti2_intrinsics(intr)
    assert np.allclose(k[(0, 1)], [725.0087, 725.0087, 620.5, 187])
    intr.write_text("frame cameraID K[0,0] K[1,1] K[0,2] K[1,2]\n0 0 725.0087 725.0087 620.5\n")
    with pytest.raises(DatasetError, match=r"intrinsic.txt:2: expected 6 columns, found 5"):
        read_vkitti2_intrinsics(intr)
    extr = tmp_path / "extrinsic.txt"
    eye = " ".join(str(v) for v in np.eye(4).ravel())
    extr.write_text(f"frame cameraID r1,1 ...\n0 0 {eye}\n0 1 {eye}\n")
    assert np.allclose(read_vkitti2_extrinsics(extr)[(0, 0)], np.eye(4))
    extr.write_text(f"frame cameraID r1,1 ...\n0 0 {eye}\n0 0 {eye}\n")
    with pytest.raises(DatasetError, match=r"extrinsic.txt:3: frame 0 camera 0 listed twice"):
        read_vkitti2_extrinsics(extr)
    bad = " ".join(str(v) for v in (2 * np.eye(4)).ravel())
    extr.write_text(f"x\n0 0 {bad}\n")
    with pytest.raises(DatasetError, match="not a rigid"):
        read_vkitti2_extrinsics(extr)


@pytest.mark.parametrize("src, dst", [(621, 320), (320, 621), (1242, 320), (96, 188)])
def test_resize_nearest_takes_the_pixel_under_each_centre(src, dst):
    # column and row indices as values: each output pixel holds the input pixel its centre falls in
    image = np.add.outer(np.arange(src) * 10000, np.arange(src)).astype(np.float32)
    out = resize_nearest(image, dst, dst)
    centre = (np.arange(dst) + 0.5) * src / dst - 0.5  # each output centre in input pixels
    for taken in (out[0] % 10000, out[:, 0] // 10000):
        assert np.abs(taken - centre).max() <= 0.5 + 1e-6  # a centre on a border may go either way


def test_scaled_rig_and_checks():
    rig = RIG_PRESETS["kitti"]
    half = rig.scaled(0.5)
    assert half.width_px == round(rig.width_px * 0.5)
    assert half.fx_px == pytest.approx(rig.fx_px * half.width_px / rig.width_px)
    # depth from disparity is scale invariant when disparity scales with the image
    assert half.depth_from_disparity(np.array([10.0]))[0] == pytest.approx(
        rig.depth_from_disparity(np.array([10.0 * rig.width_px / half.width_px]))[0]
    )
    with pytest.raises(CameraError):
        rig.scaled(0.0)
    with pytest.raises(CameraError, match="rig is"):
        rig.check_image(np.zeros((10, 10, 3), np.uint8), "left")
