# syntax=docker/dockerfile:1
# The simulated vehicle: `edgempc vehicle`. Build from the repo root:
#   docker build -f deploy/edge.Dockerfile -t edgempc-vehicle:0.1.0 .
# Stage 1 builds the project's wheel; the image itself holds no sources, only the install.

FROM python:3.11-slim AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY configs/ configs/
COPY edgempc/ edgempc/
COPY edge_controller/ edge_controller/
COPY vehicle_sim/ vehicle_sim/
COPY mavlink_bridge/ mavlink_bridge/
COPY failsafe/ failsafe/
COPY runlog/ runlog/
COPY geometry/ geometry/
COPY bench/ bench/
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    HOME=/tmp \
    MPLCONFIGDIR=/tmp/matplotlib
COPY --from=build /wheels /wheels
# The wheel's own pins (pymavlink, casadi, eclipse-zenoh ...) fix the dependency versions.
RUN pip install --no-cache-dir /wheels/*.whl \
    && rm -rf /wheels \
    && groupadd --gid 10001 edgempc \
    && useradd --uid 10001 --gid 10001 --no-create-home --home-dir /tmp \
        --shell /usr/sbin/nologin edgempc \
    && mkdir -p /data && chown 10001:10001 /data
COPY --chmod=0755 deploy/vehicle-entrypoint.sh /usr/local/bin/edgempc-vehicle
USER 10001:10001
WORKDIR /data
# Resolves EDGE_HOST once, then `edgempc vehicle --connect udpout:<ip>:EDGE_PORT ARGS...`.
ENTRYPOINT ["/usr/local/bin/edgempc-vehicle"]
CMD ["--connect", "udpout:127.0.0.1:14540"]
