"""``sbev sim``: render a drive, or a preview sheet of one frame in every weather."""

from __future__ import annotations

from pathlib import Path

from sbev.errors import ConfigError
from sbev.sim.scene import SimConfig


def run_sim(action: str, out: Path, options: dict, workers: int, frame: int) -> None:
    config = SimConfig.model_validate(options)
    if action == "render":
        from sbev.sim.run import simulate

        path = simulate(config, out, workers=workers)
        print(f"wrote {path}")
    elif action == "preview":
        from sbev.sim.preview import preview

        if out.suffix.lower() != ".png":
            raise ConfigError(f"--out for a preview is a .png file, not {out}")
        if config.frames is None and config.length_m is None:
            config = config.model_copy(update={"frames": frame + 1})
        print(f"wrote {preview(config, out, frame)}")
    else:
        raise ConfigError(f"unknown sim action {action!r}: render or preview")
