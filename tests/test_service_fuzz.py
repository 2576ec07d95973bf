"""Schemathesis against the live server's OpenAPI schema: no generated request may cause a 5xx."""

import subprocess
import sys
from pathlib import Path

from tests.servers import ADMIN_TOKEN, API_KEYS


def test_fuzzing_the_openapi_schema_finds_no_server_error(server, tmp_path):
    exe = Path(sys.executable).parent / "schemathesis"
    r = subprocess.run(
        [
            str(exe),
            "run",
            f"{server.http_url}/openapi.json",
            "--checks",
            "not_a_server_error",
            "--max-examples",
            "25",
            "--seed",
            "1",
            "-H",
            f"X-API-Key: {API_KEYS[0]}",
            "-H",
            f"Authorization: Bearer {ADMIN_TOKEN}",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,  # schemathesis keeps its cache in the working directory
    )
    assert r.returncode == 0, r.stdout[-6000:]
    assert "passed" in r.stdout and "not_a_server_error" not in r.stdout.split("SUMMARY")[-1]
