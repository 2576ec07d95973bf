"""Python clients of the S-BEV localization service: :class:`LocalizationClient` (HTTP) and
:class:`StreamingClient` (gRPC), with typed results and one exception root, :class:`ClientError`."""

from client.http import LocalizationClient
from client.results import ClientError, Estimate, Measurement, SessionInfo
from client.streaming import StreamingClient

__all__ = ["ClientError", "Estimate", "LocalizationClient", "Measurement", "SessionInfo", "StreamingClient"]
