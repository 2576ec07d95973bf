import numpy as np

from sbev.bev import BevSpec
from sbev.datasets import open_drive
from sbev.labels import SBEV_CLASSES
from sbev.pipeline import drive_sbevs
from tests.conftest import tiny_rig, write_street_drive


def test_stereo_sbev_agrees_with_ground_truth_depth(tmp_path):
    rig = tiny_rig(width=640, height=192, fx=360.0)
    drive = open_drive(write_street_drive(tmp_path / "d", frames=5, rig=rig))
    spec = BevSpec(size_px=160, m_per_px=0.2)
    seg = drive.label_segmenter()
    stereo = dict(drive_sbevs(drive, spec, seg, depth="stereo"))
    truth = dict(drive_sbevs(drive, spec, seg, depth="gt"))
    assert sorted(stereo) == list(range(5))
    a, b = stereo[4], truth[4]
    both = (a > 0) & (b > 0)
    assert both.sum() > 0.6 * (b > 0).sum()  # stereo fills most of what exact depth fills
    assert (a[both] == b[both]).mean() > 0.85  # and with the same classes
    road = SBEV_CLASSES.id_of("road")
    # the road strip: 8 m wide, centred
    cols = np.nonzero(a[spec.size_px - 40] == road)[0]
    assert abs(len(cols) * spec.m_per_px - 8.0) < 1.0 and abs(cols.mean() - 79.5) < 2
    # accumulation fills more than a single frame does
    single = dict(drive_sbevs(drive, spec.model_copy(update={"frames_accumulated": 1}), seg, depth="stereo"))
    assert (a > 0).sum() > (single[4] > 0).sum()
