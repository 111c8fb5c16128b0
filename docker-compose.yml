# rlps on one Docker host: a parameter server, N workers and (profile
# "monitoring") Prometheus + Grafana.
#
#   docker compose up -d --build                       # server + 3 workers (CartPole-v1, l-weighted)
#   RLPS_WORKERS=5 docker compose up -d                # 5 workers; the server's barrier waits for 5
#   RLPS_MODE=async RLPS_ALGO=impala RLPS_LR=1e-3 docker compose up -d   # IMPALA workers, async server
#   docker compose --profile monitoring up -d          # + Prometheus :9090 and Grafana :3000
#   docker compose logs -f parameter-server
#   docker compose down          # keeps the checkpoint volume; `down -v` forgets the run
#
# Settings come from the environment (or an .env file next to this file); each
# RLPS_* variable is the matching `rlps server` / `rlps worker` flag.
# `--scale worker=N` also works, but set RLPS_WORKERS=N as well so the barrier
# size matches (a barrier larger than the workers closes each round only at the
# barrier timeout).

# One image per role, both built from deploy/Dockerfile (targets `server` and
# `worker`): the server's carries no simulators. `docker compose build` (or
# `up --build`) builds both.
x-rlps-build-args: &rlps-build-args
  BASE_IMAGE: ${RLPS_BASE_IMAGE:-python:3.11-slim-bookworm}
  WHEELS: ${RLPS_WHEELS:-}

x-rlps-container: &rlps-container
  init: true                       # forwards SIGTERM, reaps children
  read_only: true                  # as in deploy/k8s: only /tmp and the volumes are writable
  tmpfs: [/tmp]

services:
  parameter-server:
    <<: *rlps-container
    image: ${RLPS_SERVER_IMAGE:-rlps-server:latest}
    build:
      context: .
      dockerfile: deploy/Dockerfile
      target: server
      args: *rlps-build-args
    command:
      - server
      - --checkpoint-dir
      - /var/lib/rlps/checkpoints
      - --resume
      - --round-log
      - /var/lib/rlps/checkpoints/rounds.jsonl
    environment:
      RLPS_HOST: 0.0.0.0
      RLPS_PORT: "50051"
      # The Session protocol on a plain TCP port, offered at Join to workers that do not share
      # this container's /dev/shm. The port offered is this one: a worker on another machine
      # reaches it only where RLPS_SESSION_HOST_PORT publishes it under the same number (the
      # default); elsewhere such a worker falls back to gRPC by itself.
      RLPS_SESSION_PORT: "50052"
      RLPS_METRICS_PORT: "9100"
      RLPS_WORKERS: ${RLPS_WORKERS:-3}
      RLPS_MIN_WORKERS: ${RLPS_MIN_WORKERS:-1}
      RLPS_BARRIER_TIMEOUT: ${RLPS_BARRIER_TIMEOUT:-30}
      RLPS_AGGREGATOR: ${RLPS_AGGREGATOR:-l-weighted}
      # sync: the paper's barrier (PPO workers); async: every push applied at once (A3C,
      # IMPALA: set RLPS_ALGO for the workers too, e.g. RLPS_MODE=async RLPS_ALGO=a3c RLPS_LR=1e-3)
      RLPS_MODE: ${RLPS_MODE:-sync}
      RLPS_MAX_STALENESS: ${RLPS_MAX_STALENESS:-}   # async: refuse pushes more than S versions behind
      RLPS_LR: ${RLPS_LR:-}                          # empty: the server's default
      RLPS_SEED: ${RLPS_SEED:-0}
      RLPS_CHECKPOINT_INTERVAL: ${RLPS_CHECKPOINT_INTERVAL:-1}
      RLPS_TOKEN: ${RLPS_TOKEN:-}          # empty: no token
    volumes:
      - checkpoints:/var/lib/rlps/checkpoints
    ports:
      - ${RLPS_PUBLISH_ADDR:-0.0.0.0}:${RLPS_GRPC_HOST_PORT:-50051}:50051
      - ${RLPS_PUBLISH_ADDR:-0.0.0.0}:${RLPS_SESSION_HOST_PORT:-50052}:50052
      - ${RLPS_PUBLISH_ADDR:-0.0.0.0}:${RLPS_METRICS_HOST_PORT:-9100}:9100
    # The image's deploy/healthcheck.py (grpc.health.v1 Check on the server's port), with a
    # shorter interval than the image's so that the workers start sooner.
    healthcheck:
      test: ["CMD", "/opt/rlps/bin/python", "/opt/rlps/bin/rlps-healthcheck"]
      interval: 5s
      timeout: 4s
      retries: 5
      start_period: 60s
    restart: unless-stopped
    # Same-host fast path: the workers join this container's IPC namespace, so they share
    # its /dev/shm and tensors skip the byte stream (negotiated at Join; after a server
    # restart the workers' probe fails and they stream until they are recreated).
    ipc: shareable
    shm_size: ${RLPS_SHM_SIZE:-1g}        # room for 2 released versions + 1 push per worker

  worker:
    <<: *rlps-container
    image: ${RLPS_WORKER_IMAGE:-rlps-worker:latest}
    build:
      context: .
      dockerfile: deploy/Dockerfile
      target: worker
      args: *rlps-build-args
    command: ["worker"]
    ipc: "service:parameter-server"   # shares the server's /dev/shm (see above)
    environment:
      RLPS_SERVER: ${RLPS_SERVER:-parameter-server:50051}   # another machine: RLPS_SERVER=host:50051
      RLPS_NAME: "{hostname}"   # the container's hostname survives restarts: a restarted worker rejoins as itself
      RLPS_ENV: ${RLPS_ENV:-CartPole-v1}
      RLPS_NET: ${RLPS_NET:-small}
      RLPS_ALGO: ${RLPS_ALGO:-ppo}               # ppo (sync), a3c or impala (RLPS_MODE=async)
      RLPS_N_STEPS: ${RLPS_N_STEPS:-}            # a3c / impala segment length; empty: 20
      RLPS_METRICS_PORT: "9100"
      RLPS_TORCH_THREADS: ${RLPS_TORCH_THREADS:-1}
      RLPS_TOKEN: ${RLPS_TOKEN:-}
      OMP_NUM_THREADS: "1"
    depends_on:
      parameter-server:
        condition: service_healthy
    deploy:
      replicas: ${RLPS_WORKERS:-3}
    # deploy/healthcheck.py again: for a worker, GET /metrics on RLPS_METRICS_PORT
    healthcheck:
      test: ["CMD", "/opt/rlps/bin/python", "/opt/rlps/bin/rlps-healthcheck"]
      interval: 10s
      timeout: 4s
      retries: 3
      start_period: 60s
    restart: unless-stopped

  prometheus:
    image: ${PROMETHEUS_IMAGE:-prom/prometheus:v2.53.0}
    profiles: ["monitoring"]
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=${PROMETHEUS_RETENTION:-7d}
      - --web.listen-address=:9090
    volumes:
      - ./deploy/prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus-data:/prometheus
    ports:
      - ${RLPS_PUBLISH_ADDR:-0.0.0.0}:${PROMETHEUS_HOST_PORT:-9090}:9090
    depends_on:
      parameter-server:
        condition: service_healthy
    restart: unless-stopped

  grafana:
    image: ${GRAFANA_IMAGE:-grafana/grafana:11.1.0}
    profiles: ["monitoring"]
    environment:
      GF_SECURITY_ADMIN_USER: ${GRAFANA_ADMIN_USER:-admin}
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/rlps.json
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - ${RLPS_PUBLISH_ADDR:-0.0.0.0}:${GRAFANA_HOST_PORT:-3000}:3000
    depends_on: [prometheus]
    restart: unless-stopped

volumes:
  checkpoints:
  prometheus-data:
  grafana-data:
