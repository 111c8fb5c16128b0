# rlps on Kubernetes: one parameter server (StatefulSet, checkpoints on a PVC)
# and N workers (Deployment). Render with `kubectl kustomize deploy/k8s/overlays/dev`.
# Keep RLPS_WORKERS (the server's barrier size) equal to the worker replicas:
#   kubectl -n rlps scale deploy/rlps-worker --replicas=N   and set RLPS_WORKERS=N
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: rlps
labels:
  - pairs:
      app.kubernetes.io/part-of: rlps
    includeSelectors: false
resources:
  - namespace.yaml
  - server.yaml
  - worker.yaml
configMapGenerator:
  - name: rlps-config
    literals:
      - RLPS_ENV=CartPole-v1
      - RLPS_NET=small
      - RLPS_AGGREGATOR=l-weighted
      # sync + ppo: the paper's barrier; async + a3c or impala: every push applied at once
      - RLPS_MODE=sync
      - RLPS_ALGO=ppo
      - RLPS_WORKERS=3
      - RLPS_MIN_WORKERS=1
      - RLPS_BARRIER_TIMEOUT=30
      - RLPS_SEED=0
      - RLPS_CHECKPOINT_INTERVAL=1
# One image per role (deploy/Dockerfile, targets server and worker); the server's
# has no simulators.
images:
  - name: rlps-server
    newName: rlps-server
    newTag: latest
  - name: rlps-worker
    newName: rlps-worker
    newTag: latest
