"""The gRPC wire messages, built at import from ``proto/sbev/v1/localization.proto``.

No generated code is kept in the tree: the .proto is compiled in memory (grpcio-tools' protoc to
a descriptor set, then protobuf's message factory), so the messages always match the file. The
server and the Python client both take their message classes from here; other clients generate
their own stubs from the same file.
"""

from __future__ import annotations

import os
import tempfile
from functools import lru_cache
from pathlib import Path
from types import SimpleNamespace

from sbev.errors import SbevError

PROTO_FILE = "sbev/v1/localization.proto"
SERVICE_NAME = "sbev.v1.Localization"


class WireError(SbevError):
    """The .proto cannot be found or compiled."""


def proto_root() -> Path:
    """Where ``sbev/v1/localization.proto`` lies: ``$SBEV_PROTO_DIR``, else the repository's ``proto/``."""
    env = os.environ.get("SBEV_PROTO_DIR")
    root = Path(env) if env else Path(__file__).resolve().parents[1] / "proto"
    if not (root / PROTO_FILE).is_file():
        raise WireError(f"{root / PROTO_FILE}: not found (set SBEV_PROTO_DIR to the folder holding sbev/v1)")
    return root


@lru_cache(maxsize=1)
def messages() -> SimpleNamespace:
    """Message classes by name (``messages().Frame`` ...) and the file's descriptor pool."""
    import grpc_tools
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from grpc_tools import protoc

    root = proto_root()
    include = Path(grpc_tools.__file__).parent / "_proto"
    with tempfile.TemporaryDirectory(prefix="sbev-proto-") as tmp:
        out = Path(tmp) / "set.pb"
        rc = protoc.main(
            ["protoc", f"-I{root}", f"-I{include}", "--include_imports", f"--descriptor_set_out={out}", PROTO_FILE]
        )
        if rc != 0 or not out.is_file():
            raise WireError(f"{root / PROTO_FILE}: protoc failed (exit {rc})")
        files = descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes())
    pool = descriptor_pool.DescriptorPool()
    for f in files.file:
        pool.Add(f)
    classes = message_factory.GetMessageClassesForFiles([PROTO_FILE], pool)
    by_name = {name.rsplit(".", 1)[-1]: cls for name, cls in classes.items()}
    return SimpleNamespace(pool=pool, **by_name)


def method_path(name: str) -> str:
    return f"/{SERVICE_NAME}/{name}"
