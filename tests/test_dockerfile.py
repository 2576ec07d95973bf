"""No Docker engine runs here: the Dockerfile is checked by reading it."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def instructions():
    text = re.sub(r"\\\n", " ", (ROOT / "Dockerfile").read_text())
    return [line.strip() for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]


def test_every_copied_path_exists():
    copies = [line.split()[1:] for line in instructions() if line.startswith("COPY") and "--from" not in line]
    assert copies
    for args in copies:
        for src in args[:-1]:
            assert (ROOT / src).exists(), f"Dockerfile copies {src}, which is not in the repository"


def test_multi_stage_non_root_with_healthcheck_and_no_torch():
    lines = instructions()
    stages = [i for i, line in enumerate(lines) if line.startswith("FROM")]
    assert len(stages) >= 2
    runtime = lines[stages[-1] :]
    user = [line for line in runtime if line.startswith("USER")]
    assert user and user[-1].split()[1] not in ("root", "0")
    assert any(line.startswith("HEALTHCHECK") and "/healthz" in line for line in runtime)
    assert not any("torch" in line or "[train" in line for line in lines if not line.startswith("#"))
    entry = next(line for line in runtime if line.startswith("ENTRYPOINT"))
    assert '"serve"' in entry and any("SBEV_PROTO_DIR=/app/proto" in line for line in runtime)
