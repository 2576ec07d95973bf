# The serving image: HTTP :8000 and gRPC :50051, no torch (maps are built elsewhere with
# `sbev map build` and mounted at /maps or uploaded through the admin API).
#
#   docker build -t sbev .
#   docker run -p 8000:8000 -p 50051:50051 -v $PWD/maps:/maps:ro -e SBEV_MAP=/maps/demo.tar.gz sbev
#
# Every setting is an SBEV_* variable (README, "Configuration"); map versions live in /data/maps.

FROM python:3.11-slim AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
COPY pyproject.toml README.md ./
COPY sbev ./sbev
COPY models ./models
COPY service ./service
COPY client ./client
# the runtime dependencies only: the [train] extra (torch) is left out on purpose
RUN pip install .

FROM python:3.11-slim AS runtime
RUN useradd --create-home --uid 10001 sbev && mkdir -p /data/maps /maps && chown -R sbev /data
COPY --from=build /opt/venv /opt/venv
COPY proto /app/proto
ENV PATH=/opt/venv/bin:$PATH \
    SBEV_PROTO_DIR=/app/proto \
    SBEV_HOST=0.0.0.0 \
    SBEV_HTTP_PORT=8000 \
    SBEV_GRPC_PORT=50051 \
    SBEV_MAP_STORE=/data/maps
USER sbev
WORKDIR /data
VOLUME ["/data"]
EXPOSE 8000 50051
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=3)"]
ENTRYPOINT ["sbev", "serve"]
