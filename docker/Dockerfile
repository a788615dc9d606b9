# syntax=docker/dockerfile:1
#
# One image for the whole stack: the formation service (`gcs serve`), the SITL fleet
# (`vehicle_sim`) and the link emulator (`protocol.linkemu`). The entry point is
# `python -m`, so the command picks the program:
#
#   docker run --rm formation-consensus:local gcs check /missions/paper-section4.yaml
#   docker run --rm formation-consensus:local vehicle_sim --help
#   docker run --rm formation-consensus:local protocol.linkemu --help
#
# Build from the repository root (the context); BuildKit reads the ignore patterns of
# this file from docker/Dockerfile.dockerignore:
#
#   docker build -f docker/Dockerfile -t formation-consensus:local .

# --- build: the project and its dependencies as wheels --------------------------------
FROM python:3.11-slim AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY gcs ./gcs
COPY protocol ./protocol
COPY vehicle_sim ./vehicle_sim
COPY specerrors ./specerrors
# `pip install .` in two steps: build every wheel here (runtime dependencies only, no
# test extra), install them in the runtime stage, so no source tree, build directory or
# wheel file ends up in the final image.
RUN pip wheel --wheel-dir /wheels .

# --- runtime ----------------------------------------------------------------------------
FROM python:3.11-slim
LABEL org.opencontainers.image.title="formation-consensus" \
      org.opencontainers.image.description="Multi-UAV formation service, SITL fleet and link emulator (MAVLink)" \
      org.opencontainers.image.licenses="MIT"
ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg \
    MPLCONFIGDIR=/tmp/matplotlib
RUN --mount=type=bind,from=build,source=/wheels,target=/wheels \
    pip install --no-index --find-links=/wheels formation-consensus
# A fixed non-root uid; /runs belongs to it so that a named volume mounted there
# (initialised from the image) is writable by the service.
RUN groupadd --system --gid 10001 formation \
 && useradd --system --uid 10001 --gid formation --home-dir /home/formation \
        --create-home --shell /usr/sbin/nologin formation \
 && mkdir -p /runs \
 && chown formation:formation /runs
COPY docker/udp_bound.py /opt/formation/udp_bound.py
USER formation
WORKDIR /home/formation
ENTRYPOINT ["python", "-m"]
CMD ["gcs", "--help"]
