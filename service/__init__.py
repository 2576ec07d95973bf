"""The localization service (FastAPI + gRPC), landing with the service issue. Never imports torch."""
