# rlps images, one per role; `rlps` is the entrypoint of both.
#   server  the parameter server: the core dependencies only (torch, gRPC, ...),
#           no simulators and no report stack. The default target.
#   worker  the same layers plus the worker extra (gymnasium with Box2D and MuJoCo);
#           it can run every subcommand except `rlps experiment` / `rlps report`.
#
# The usual way (public base image, PyPI, CPU torch from the PyTorch index):
#   docker build -f deploy/Dockerfile --target server -t rlps-server .
#   docker build -f deploy/Dockerfile --target worker -t rlps-worker .
# Offline (no registry, no index): add
#     --build-arg BASE_IMAGE=rlps-base:bookworm --build-arg WHEELS=wheels
#   (wheels/: a folder in the build context).
# BASE_IMAGE must be Debian/Ubuntu-like with python3 >= 3.11 and its venv module.
# WHEELS holds every wheel the role needs (pip download / pip wheel on a host with
# the same Python and platform, torch being the CPU wheel); pip then runs with
# --no-index --find-links and never reaches an index.
#
# Layers, bottom up: base image | core dependencies | (worker: worker extra) | the
# project. The two images share the first two, and a code change rebuilds only the
# last, small one.

ARG BASE_IMAGE=python:3.11-slim-bookworm

# ---------------------------------------------------------------- core dependencies
FROM ${BASE_IMAGE} AS core-deps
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
# The core dependencies of pyproject.toml: this layer (and the runtime stages' copy
# of it) is rebuilt only when they change, not when the code does.
COPY pyproject.toml deploy/requirements.py /tmp/
RUN set -eu; \
    if [ -n "${WHEELS}" ]; then set -- --no-index --find-links /wheels; else set --; fi; \
    /opt/rlps/bin/python /tmp/requirements.py /tmp/pyproject.toml > /tmp/requirements.txt; \
    /opt/rlps/bin/pip install "$@" -r /tmp/requirements.txt; \
    # torch's C++ headers (for building extensions), its C++ test binaries and
    # protoc: ~190 MB that nothing loads at run time (bin/torch_shm_manager stays:
    # import torch needs it).
    torch=$(/opt/rlps/bin/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")/torch; \
    rm -rf "$torch/include" "$torch/test"; \
    rm -f "$torch"/bin/test_* "$torch"/bin/*Test "$torch"/bin/protoc*; \
    /opt/rlps/bin/python -c "import torch; p = torch.zeros(1, requires_grad=True); \
        o = torch.optim.Adam([p]); p.grad = torch.ones(1); o.step(); assert p.item() < 0"

# ---------------------------------------------------------------- worker extra
# Installed on top of the core with the core's versions pinned (a worker
# dependency that wanted another numpy fails here instead of silently replacing
# a file of the shared layer); only the new distributions are collected.
FROM core-deps AS worker-deps
ARG WHEELS=
COPY deploy/collect-dist.py /tmp/collect-dist.py
RUN set -eu; \
    if [ -n "${WHEELS}" ]; then set -- --no-index --find-links /wheels; else set --; fi; \
    /opt/rlps/bin/python /tmp/collect-dist.py --names > /tmp/core-dists.txt; \
    /opt/rlps/bin/pip freeze --all > /tmp/core-pins.txt; \
    /opt/rlps/bin/python /tmp/requirements.py /tmp/pyproject.toml --only worker > /tmp/worker.txt; \
    /opt/rlps/bin/pip install "$@" -c /tmp/core-pins.txt -r /tmp/worker.txt; \
    /opt/rlps/bin/pip check; \
    /opt/rlps/bin/python /tmp/collect-dist.py /worker-root --except /tmp/core-dists.txt

# ---------------------------------------------------------------- the project
FROM core-deps AS build
ARG WHEELS=
# The context minus deploy/Dockerfile.dockerignore.
COPY . /src
RUN set -eu; \
    if [ -n "${WHEELS}" ]; then set -- --no-index --find-links /wheels; else set --; fi; \
    /opt/rlps/bin/pip install "$@" --no-deps /src; \
    /opt/rlps/bin/pip check; \
    /opt/rlps/bin/rlps server --help >/dev/null; \
    /opt/rlps/bin/python /src/deploy/collect-dist.py /app-root rlps

# ---------------------------------------------------------------- common runtime
FROM ${BASE_IMAGE} AS runtime
LABEL org.opencontainers.image.title="rlps"
COPY --from=core-deps /opt/rlps /opt/rlps
# The image's HEALTHCHECK (below, and compose's healthcheck) runs this script, not
# `rlps health`: it finds the container's rlps process and checks it by its role.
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
    LANG=C.UTF-8
USER 10001:10001
WORKDIR /var/lib/rlps
EXPOSE 50051 50052 9100
# deploy/healthcheck.py: for a server, grpc.health.v1 on its gRPC port; for a
# worker, its /metrics (when --metrics-port is set) or the process being alive.
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
    CMD ["/opt/rlps/bin/python", "/opt/rlps/bin/rlps-healthcheck"]
ENTRYPOINT ["rlps"]

# ---------------------------------------------------------------- worker image
FROM runtime AS worker
LABEL org.opencontainers.image.description="rlps worker: PPO workers on gymnasium (Box2D, MuJoCo)"
COPY --from=worker-deps /worker-root/ /
COPY --from=build /app-root/ /
# the merged layers: every requirement met, the worker's imports load
RUN PIP_DISABLE_PIP_VERSION_CHECK=1 /opt/rlps/bin/pip check && rlps worker --help >/dev/null
CMD ["worker"]

# ---------------------------------------------------------------- server image (default target)
FROM runtime AS server
LABEL org.opencontainers.image.description="rlps parameter server (no simulators, no report stack)"
COPY --from=build /app-root/ /
CMD ["server"]
