"""A tracked frame's trip through ``TrackPool`` against the step's own time (docs/experiments.md's
"Tracking workers behind their own pipes"): ``python docs/bench/track_pipes/round_trip.py TREE
BUNDLE DRIVE``, TREE the source tree whose ``service.track_pool`` is timed. One worker, one calling
thread, the drive's frames in order from an empty filter; the S-BEVs are made from the drive's
stereo pairs first, as a client does. Only tracked frames (straight from the filter's prediction)
past the first ten are counted."""

import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main(tree: str, bundle: Path, drive_path: Path) -> None:
    # before any import of the project, so that all of it is TREE's (an older tree has no
    # LocalSbev.drive_frames: the S-BEVs are made here frame by frame); spawned workers inherit the path
    sys.path.insert(0, tree)
    from client.local_sbev import LocalSbev
    from sbev.datasets import open_drive
    from sbev.filter import LocalizationFilter
    from sbev.tracking import TrackConfig
    from service.maps import MapStore
    from service.track_pool import StepInputs, TrackPool

    drive = open_drive(drive_path)
    speed, yaw, fixes = drive.sensor_rows()
    local = LocalSbev(bundle, drive.rig)
    n = min(len(drive), 301)
    ts = drive.timestamps_s
    sbevs = [local.frame(float(ts[i]), speed[i], yaw[i], drive.left_rgb(i), drive.right_rgb(i)) for i in range(n)]
    with tempfile.TemporaryDirectory() as tmp:
        store = MapStore(Path(tmp))
        rt = store.activate(store.import_if_new(bundle))
        pool = TrackPool(1)
        try:
            pool.warm(rt.recipe())
            conf, state = TrackConfig(), LocalizationFilter().to_bytes()
            trip, own = [], []
            for i, raster in enumerate(sbevs):
                xy, sigma = fixes.get(i, (None, None))
                inputs = StepInputs(float(ts[i] - ts[0]), float(speed[i]), float(yaw[i]), raster, xy, sigma)
                t = time.perf_counter()
                step, state = pool.step(rt.recipe(), conf, state, inputs)
                ms = (time.perf_counter() - t) * 1e3
                if i > 10 and step.measurement is not None and step.measurement.direct:
                    trip.append(ms)
                    own.append(step.timings_ms["total"])
        finally:
            pool.close()
    trip_ms, own_ms = np.array(trip), np.array(own)
    print(
        f"{len(trip_ms)} tracked frames: the trip p50 {np.median(trip_ms):.2f} ms, the step's own p50 "
        f"{np.median(own_ms):.2f} ms, the difference p50 {np.median(trip_ms - own_ms):.2f} ms"
    )


if __name__ == "__main__":
    main(sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3]))
