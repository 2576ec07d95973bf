"""Real servers for the end-to-end tests: ``sbev serve`` in a subprocess (uvicorn + grpc.aio), and
a real ``redis-server`` (the one `.ci/run` starts, named by ``SBEV_TEST_REDIS``, or a private one)."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest

from service.process import start_server as _start

ADMIN_TOKEN = "test-admin-token-0123456789"
API_KEYS = ("key-a", "key-b")


def start_server(bundle, workdir: Path, env: dict | None = None, args: tuple = (), map_store=None):
    """A real server on two worker threads (the CI machine's cores)."""
    return _start(bundle, workdir, {"SBEV_CPU_WORKERS": "2", **(env or {})}, args, map_store)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def redis_server(workdir: Path):
    """(url, process or None): ``SBEV_TEST_REDIS`` when set (flushed), else a private redis-server.
    A missing server fails the test: Redis sessions are part of the product."""
    import redis

    url = os.environ.get("SBEV_TEST_REDIS")
    if url:
        redis.Redis.from_url(url).flushdb()
        return url, None
    exe = shutil.which("redis-server")
    if exe is None:
        pytest.fail("redis-server not found: install it (apt-get install -y redis-server) or set SBEV_TEST_REDIS")
    port = free_port()
    proc = subprocess.Popen(
        [exe, "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no", "--dir", str(workdir)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"redis://127.0.0.1:{port}/0"
    client = redis.Redis.from_url(url)
    for _ in range(100):
        try:
            client.ping()
            return url, proc
        except redis.ConnectionError:
            time.sleep(0.05)
    proc.kill()
    pytest.fail("redis-server did not start")
