import shutil

import cv2
import numpy as np
import pytest

from sbev.camera import CameraMount
from sbev.datasets import open_drive
from sbev.datasets.drive import integrate_odometry
from sbev.datasets.kitti import KittiDrive
from sbev.datasets.sensors import read_gnss, read_ins, read_times
from sbev.datasets.vkitti2 import VKitti2Drive, VKitti2Writer, read_colors
from sbev.errors import DatasetError
from sbev.labels import SBEV_CLASSES
from sbev.routes import load_route
from sbev.scenes import PlanarStreet
from tests.conftest import SYNTH_COLORS, tiny_rig, write_street_drive
from tests.test_camera import KITTI00_CALIB


def test_vkitti2_round_trip(street_drive):
    drive = open_drive(street_drive)
    assert isinstance(drive, VKitti2Drive) and len(drive) == 6
    rig = tiny_rig()
    assert drive.rig.baseline_m == pytest.approx(rig.baseline_m, abs=1e-6)
    assert drive.rig.fx_px == pytest.approx(rig.fx_px) and drive.rig.width_px == rig.width_px
    assert drive.rig.mount == rig.mount  # from rig.json
    expected = np.stack([np.arange(6.0), np.zeros(6), np.zeros(6)], axis=1)
    assert np.allclose(drive.poses_map, expected, atol=1e-6)
    assert np.allclose(drive.timestamps_s, np.arange(6) * 0.1)
    _, right, depth, ids = PlanarStreet().render_stereo(rig, x_offset_m=2.0)
    expected_depth = np.where(depth > 0, np.minimum(np.round(depth * 100) / 100, 655.35), 655.35)  # 65535 cm = far/sky
    assert np.allclose(drive.gt_depth_m(2), expected_depth, atol=0.006)
    assert np.array_equal(drive.gt_class_ids(2), ids)  # labels are lossless
    assert np.abs(drive.right_rgb(2).astype(int) - right).mean() < 6  # JPEG, quality 95
    assert drive.gnss is not None and np.allclose(drive.gnss.xy_m, expected[:, :2] + 0.5)
    assert drive.ins is not None and np.allclose(drive.ins.speed_mps, 10.0)


def test_vkitti2_turning_poses_and_mount_offsets(tmp_path):
    rig = tiny_rig().model_copy(
        update={"mount": CameraMount(height_m=1.2, pitch_rad=0.05, forward_m=1.5, lateral_m=0.3, yaw_rad=0.02)}
    )
    poses = np.array([[0.0, 0.0, 0.0], [5.0, 1.0, 0.4], [8.0, 4.0, 1.2], [-3.0, 2.0, -2.9]])
    img = np.zeros((rig.height_px, rig.width_px, 3), np.uint8)
    with VKitti2Writer(tmp_path / "v", rig) as w:
        for k, p in enumerate(poses):
            w.write_frame(k, p, img, img)
        w.finish(np.arange(4) * 0.1)
    drive = open_drive(tmp_path / "v")
    assert np.allclose(drive.poses_map, poses, atol=1e-6)
    assert drive.rig.mount == rig.mount


def test_writer_is_atomic(tmp_path):
    rig = tiny_rig()
    img = np.zeros((rig.height_px, rig.width_px, 3), np.uint8)
    with pytest.raises(RuntimeError):
        with VKitti2Writer(tmp_path / "v", rig) as w:
            w.write_frame(0, np.zeros(3), img, img)
            raise RuntimeError("simulated crash")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(DatasetError, match="timestamps"):
        with VKitti2Writer(tmp_path / "v", rig) as w:
            w.write_frame(0, np.zeros(3), img, img)
            w.finish(np.arange(3) * 0.1)
    assert list(tmp_path.iterdir()) == []


def test_malformed_vkitti2(street_drive):
    (street_drive / "frames" / "rgb" / "Camera_0" / "rgb_00003.jpg").unlink()
    with pytest.raises(DatasetError, match="5 images in frames/rgb/Camera_0 but 6 frames"):
        open_drive(street_drive)


def test_malformed_extrinsic_line(street_drive):
    path = street_drive / "extrinsic.txt"
    lines = path.read_text().splitlines()
    lines[3] = " ".join(lines[3].split()[:-1])
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"extrinsic.txt:4: expected 18 columns, found 17"):
        open_drive(street_drive)


def test_sensor_files_errors(tmp_path):
    p = tmp_path / "gnss.txt"
    p.write_text("# frame timestamp_s x_m y_m sigma_m\n0 0.0 1 2 3\n1 0.1 1 2\n")
    with pytest.raises(DatasetError, match=r"gnss.txt:3: expected 5 columns"):
        read_gnss(p)
    p.write_text("0 0.0 1 2 3\n0 0.1 1 2 3\n")
    with pytest.raises(DatasetError, match=r"gnss.txt:2: frame 0 does not follow frame 0"):
        read_gnss(p)
    p.write_text("0 0.0 1 2 0\n")
    with pytest.raises(DatasetError, match="sigma_m must be positive"):
        read_gnss(p)
    q = tmp_path / "ins.txt"
    q.write_text("0 0.5 1 0\n1 0.4 1 0\n")
    with pytest.raises(DatasetError, match=r"ins.txt:2: timestamp goes backwards"):
        read_ins(q)
    q.write_text("0 0.0 nan 0\n")
    with pytest.raises(DatasetError, match="NaN"):
        read_ins(q)
    t = tmp_path / "times.txt"
    t.write_text("0.0\nabc\n")
    with pytest.raises(DatasetError, match=r"times.txt:2: not a number"):
        read_times(t)
    with pytest.raises(DatasetError, match="file not found"):
        read_times(tmp_path / "none.txt")


def test_colors_file(tmp_path):
    p = tmp_path / "colors.txt"
    p.write_text("Category r g b\nRoad 100 60 100\nCar 255 127\n")
    with pytest.raises(DatasetError, match=r"colors.txt:3: expected 'Category r g b'"):
        read_colors(p)
    p.write_text("Category r g b\nRoad 100 60 300\n")
    with pytest.raises(DatasetError, match="0..255"):
        read_colors(p)
    p.write_text("Category r g b\n" + "".join(f"{n} {c[0]} {c[1]} {c[2]}\n" for n, c in SYNTH_COLORS))
    assert read_colors(p) == SYNTH_COLORS


def write_kitti_sequence(root, frames=4, rig=None):
    rig = rig or tiny_rig()
    street = PlanarStreet()
    (root / "image_0").mkdir(parents=True)
    (root / "image_1").mkdir()
    (root / "calib.txt").write_text(KITTI00_CALIB)
    (root / "times.txt").write_text("".join(f"{k * 0.1:.6e}\n" for k in range(frames)))
    rows = []
    for k in range(frames):
        left, right, _, _ = street.render_stereo(rig, x_offset_m=float(k))
        cv2.imwrite(str(root / "image_0" / f"{k:06d}.png"), cv2.cvtColor(left, cv2.COLOR_RGB2GRAY))
        cv2.imwrite(str(root / "image_1" / f"{k:06d}.png"), cv2.cvtColor(right, cv2.COLOR_RGB2GRAY))
        rows.append(f"1 0 0 0 0 1 0 0 0 0 1 {float(k)}")  # camera moves along z_w = forward
    (root / "poses.txt").write_text("\n".join(rows) + "\n")
    return root


def test_kitti_reader(tmp_path):
    root = write_kitti_sequence(tmp_path / "sequences" / "00")
    drive = open_drive(root)
    assert isinstance(drive, KittiDrive) and len(drive) == 4
    assert drive.rig.width_px == tiny_rig().width_px  # size taken from the images
    assert drive.rig.baseline_m == pytest.approx(0.5372, abs=1e-3)
    assert np.allclose(drive.poses_map[:, 0], np.arange(4)) and np.allclose(drive.poses_map[:, 1:], 0)
    assert drive.left_rgb(0).shape == (tiny_rig().height_px, tiny_rig().width_px, 3)
    assert drive.gt_depth_m(0) is None
    # the benchmark's own layout: poses/00.txt two levels up
    shutil.move(root / "poses.txt", tmp_path / "poses.txt")
    (tmp_path / "poses").mkdir()
    shutil.move(tmp_path / "poses.txt", tmp_path / "poses" / "00.txt")
    assert np.allclose(open_drive(root).poses_map[:, 0], np.arange(4))


def test_kitti_mismatched_counts(tmp_path):
    root = write_kitti_sequence(tmp_path / "00")
    (root / "times.txt").write_text("0.0\n0.1\n0.2\n")
    with pytest.raises(DatasetError, match=r"image_0: 4 images but 3 rows in times.txt"):
        open_drive(root)
    (root / "times.txt").write_text("0.0\n0.1\n0.2\n0.3\n")
    (root / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(DatasetError, match=r"poses.txt: 1 poses for 4 frames"):
        open_drive(root)


def test_open_drive_rejects_other_folders(tmp_path):
    with pytest.raises(DatasetError, match="not a drive"):
        open_drive(tmp_path)
    with pytest.raises(DatasetError, match="not found"):
        open_drive(tmp_path / "nope")


def test_odometry_fallback_integrates_ins(tmp_path):
    drive_path = write_street_drive(tmp_path / "d", frames=5)
    drive = open_drive(drive_path)
    drive.poses_map = None
    odo = drive.odometry_poses()
    assert np.allclose(odo[:, 0], np.arange(5.0)) and np.allclose(odo[:, 1:], 0)
    circle = integrate_odometry(np.arange(101) * 0.1, np.full(101, 1.0), np.full(101, 2 * np.pi / 10.0))
    assert np.allclose(circle[-1], [0.0, 0.0, 0.0], atol=1e-2)  # one full circle in 10 s


def test_routes_tum_and_georeferenced(tmp_path):
    p = tmp_path / "route.tum"
    yaw = np.linspace(0, np.pi / 2, 5)
    rows = [
        f"{k * 0.5} {500000.0 + k} {5400000.0 + 2 * k} 120.0 0 0 {np.sin(y / 2)} {np.cos(y / 2)}"
        for k, y in enumerate(yaw)
    ]
    p.write_text("# t x y z qx qy qz qw\n" + "\n".join(rows) + "\n")
    route = load_route(p)
    assert np.allclose(route.origin_m, [500000.0, 5400000.0])
    assert np.allclose(route.poses_map[:, :2], np.stack([np.arange(5), 2 * np.arange(5)], axis=1))
    assert np.allclose(route.poses_map[:, 2], yaw)
    p.write_text("0 1 2 3\n")
    with pytest.raises(DatasetError, match="12 columns"):
        load_route(p)
    with pytest.raises(DatasetError, match="not a built-in route"):
        load_route(tmp_path / "none")


def test_gt_labels_cover_street_classes(street_drive):
    ids = open_drive(street_drive).gt_class_ids(0)
    present = {SBEV_CLASSES.names[i] for i in np.unique(ids)}
    assert {"road", "sidewalk", "building", "lane_marking", "terrain"} <= present
