# rlps image: `rlps` is the entrypoint; `docker run IMAGE server ...` / `IMAGE worker ...`.
#
# The usual way (public base image, PyPI, CPU torch from the PyTorch index):
#   docker build -f deploy/Dockerfile -t rlps .
# Offline (no registry, no index):
#   docker build -f deploy/Dockerfile -t rlps \
#     --build-arg BASE_IMAGE=rlps-base:bookworm \
#     --build-arg WHEELS=wheels .        # wheels/: a folder in the build context
# BASE_IMAGE must be Debian/Ubuntu-like with python3 >= 3.11 and its venv module.
# WHEELS holds every wheel the project needs (pip download / pip wheel on a host
# with the same Python and platform, torch being the CPU wheel); pip then runs
# with --no-index --find-links and never reaches an index.

ARG BASE_IMAGE=python:3.11-slim-bookworm

# ---------------------------------------------------------------- dependencies
FROM ${BASE_IMAGE} AS deps
ARG WHEELS=
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_ROOT_USER_ACTION=ignore \
    PYTHONDONTWRITEBYTECODE=1
# deploy/no-wheels (a README) stands in when WHEELS is empty (online build).
COPY ${WHEELS:-deploy/no-wheels} /wheels/
RUN set -eu; \
    python3 -m venv /opt/rlps; \
    if [ -n "${WHEELS}" ]; then \
        set -- --no-index --find-links /wheels; torch="$*"; \
    else \
        set --; torch="--index-url ${TORCH_INDEX_URL}"; \
    fi; \
    /opt/rlps/bin/pip install "$@" --upgrade pip setuptools wheel; \
    # CPU torch first, so that nothing resolves a CUDA build
    /opt/rlps/bin/pip install ${torch} "torch==${TORCH_VERSION}"
# The dependencies of pyproject.toml: this layer (and the runtime stage's copy
# of it) is rebuilt only when they change, not when the code does.
COPY pyproject.toml /tmp/pyproject.toml
RUN set -eu; \
    if [ -n "${WHEELS}" ]; then set -- --no-index --find-links /wheels; else set --; fi; \
    /opt/rlps/bin/python -c "import tomllib; print('\n'.join(tomllib.load(open('/tmp/pyproject.toml', 'rb'))['project']['dependencies']))" \
        > /tmp/requirements.txt; \
    /opt/rlps/bin/pip install "$@" -r /tmp/requirements.txt

# ---------------------------------------------------------------- the project
FROM deps AS build
ARG WHEELS=
# The context minus deploy/Dockerfile.dockerignore.
COPY . /src
RUN set -eu; \
    if [ -n "${WHEELS}" ]; then set -- --no-index --find-links /wheels; else set --; fi; \
    /opt/rlps/bin/pip install "$@" --no-deps /src; \
    /opt/rlps/bin/pip check; \
    /opt/rlps/bin/rlps --help >/dev/null; \
    /opt/rlps/bin/python /src/deploy/collect-dist.py rlps /app-root

# ---------------------------------------------------------------- runtime stage
FROM ${BASE_IMAGE}
LABEL org.opencontainers.image.title="rlps" \
      org.opencontainers.image.description="Parameter server for distributed RL (server and worker)"
COPY --from=deps /opt/rlps /opt/rlps
COPY --from=build /app-root/ /
COPY deploy/healthcheck.py /opt/rlps/bin/rlps-healthcheck
# Non-root user 10001; /var/lib/rlps holds checkpoints (a named volume or PVC
# mounted there inherits this ownership).
RUN set -eu; \
    if command -v useradd >/dev/null; then \
        groupadd --system --gid 10001 rlps; \
        useradd --system --uid 10001 --gid 10001 --home-dir /var/lib/rlps --shell /usr/sbin/nologin rlps; \
    else \
        echo 'rlps:x:10001:' >> /etc/group; \
        echo 'rlps:x:10001:10001::/var/lib/rlps:/usr/sbin/nologin' >> /etc/passwd; \
    fi; \
    mkdir -p /var/lib/rlps/checkpoints; \
    chown -R 10001:10001 /var/lib/rlps; \
    chmod 0755 /opt/rlps/bin/rlps-healthcheck
ENV PATH=/opt/rlps/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLCONFIGDIR=/tmp/matplotlib \
    LANG=C.UTF-8
USER 10001:10001
WORKDIR /var/lib/rlps
EXPOSE 50051 9100
# Server: grpc.health.v1 on the gRPC port. Worker: its metrics endpoint (when
# --metrics-port is set) or the process being alive. See deploy/healthcheck.py.
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
    CMD ["/opt/rlps/bin/python", "/opt/rlps/bin/rlps-healthcheck"]
ENTRYPOINT ["rlps"]
CMD ["server"]
