"""``sbev serve`` in a child process: started, waited for (its ready file) and stopped with a
signal, as the benchmark, the demo and the end-to-end tests need a real server."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from service.errors import Unavailable


@dataclass
class ServerProcess:
    proc: subprocess.Popen
    http_url: str
    grpc_target: str | None
    map_store: Path
    log: Path

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 30.0) -> int:
        """Ask it to drain and stop; kill it if it has not within ``timeout_s``. Its exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                tail = self.log.read_text()[-3000:]
                raise Unavailable(f"server did not stop within {timeout_s} s:\n{tail}") from None
        return self.proc.returncode


def start_server(
    bundle: Path | None,
    workdir: Path,
    env: dict | None = None,
    args: tuple = (),
    map_store: Path | None = None,
    timeout_s: float = 120.0,
    http_port: int = 0,
    grpc_port: int = 0,
) -> ServerProcess:
    """Ports 0: any free ones; ``env`` adds SBEV_* settings; the log goes to ``workdir``."""
    workdir.mkdir(parents=True, exist_ok=True)
    stamp = time.time_ns()
    ready, log = workdir / f"ready-{stamp}.json", workdir / f"server-{stamp}.log"
    store = map_store or workdir / "maps"
    cmd = [sys.executable, "-m", "sbev.cli.main", "serve", "--http-port", str(http_port), "--grpc-port", str(grpc_port)]
    cmd += ["--map-store", str(store), "--ready-file", str(ready), *map(str, args)]
    if bundle is not None:
        cmd += ["--map", str(bundle)]
    with open(log, "wb") as fh:
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})})
    deadline = time.monotonic() + timeout_s
    while not ready.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise Unavailable(f"server did not start:\n{log.read_text()[-3000:]}")
        time.sleep(0.1)
    ports = json.loads(ready.read_text())
    grpc = f"127.0.0.1:{ports['grpc_port']}" if ports.get("grpc_port") else None
    return ServerProcess(proc, f"http://127.0.0.1:{ports['http_port']}", grpc, store, log)
