"""``sbev sim preview``: one frame in every weather, with its labels, depth and S-BEV."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sbev.bev import BevAccumulator, BevSpec, project_to_vehicle
from sbev.errors import ConfigError
from sbev.labels import SBEV_CLASSES, VKITTI2_TO_SBEV, lookup_table
from sbev.sim.classes import WORLD_CLASS_NAMES
from sbev.sim.scene import Scene, SimConfig, class_rgb
from sbev.sim.weather import WEATHERS

WORLD_TO_SBEV = lookup_table(list(WORLD_CLASS_NAMES), VKITTI2_TO_SBEV)


def preview(config: SimConfig, out: Path, frame: int = 0, weathers: list[str] | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sbev.plots import save_figure

    scene = Scene.build(config.model_copy(update={"weather": "clone"}))
    if not 0 <= frame < len(scene.plan.timestamps_s):
        raise ConfigError(f"frame {frame} is outside the drive (0..{len(scene.plan.timestamps_s) - 1})")
    names = weathers or list(WEATHERS)
    images = {}
    for name in names:
        # snow changes the world itself, so it gets a scene of its own
        sc = scene if name != "snow" else Scene.build(config.model_copy(update={"weather": "snow"}))
        left, _ = sc.render_frame(frame, name)
        images[name] = left
    base = images.get("clone", next(iter(images.values())))
    spec = BevSpec()
    acc = BevAccumulator(spec)
    rig = scene.sim_rig.rig
    raster = None
    for k in range(max(0, frame - spec.frames_accumulated + 1), frame + 1):
        r = base if k == frame else scene.render_frame(k, "clone")[0]
        raster = acc.push(project_to_vehicle(r.depth_m, WORLD_TO_SBEV[r.cls], rig, spec), scene.plan.poses_map[k])
    n = len(names) + 3
    cols = 3
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(6 * cols, 2.2 * rows + 1.5), squeeze=False)
    panels = [(name, images[name].rgb) for name in names]
    panels.append(("labels (clone)", class_rgb(base.cls)))
    depth = np.where(base.depth_m > 0, np.minimum(base.depth_m, 80.0), np.nan)
    panels.append(("depth [m], 0-80", depth))
    panels.append(("S-BEV (5 frames, ground truth)", SBEV_CLASSES.colorize(raster)))
    for ax, (title, img) in zip(axes.ravel(), panels, strict=False):
        ax.imshow(img, cmap="turbo" if img.ndim == 2 else None)
        ax.set_title(title)
        ax.axis("off")
    for ax in axes.ravel()[len(panels) :]:
        ax.axis("off")
    c = config
    where = "sidewalk" if scene.sim_rig.on_sidewalk else f"lane {0 if c.lane is None else c.lane}"
    fig.suptitle(f"{c.route} seed {c.seed}, {c.vehicle} {where}, {c.rig} {c.resolution}, frame {frame}")
    save_figure(fig, out)
    return out
