# Production: several nodes, 8 workers spread across them (podAntiAffinity),
# pinned images from your registry, bigger resources, a ServiceMonitor for the
# Prometheus Operator (CRD monitoring.coreos.com/v1) and a PodDisruptionBudget.
# Change RLPS_WORKERS together with the replicas in workers.yaml.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: rlps
resources:
  - ../../base
  - servicemonitor.yaml
  - pdb.yaml
configMapGenerator:
  - name: rlps-config
    behavior: merge
    literals:
      - RLPS_WORKERS=8
      - RLPS_MIN_WORKERS=6
      - RLPS_BARRIER_TIMEOUT=60
      - RLPS_CHECKPOINT_INTERVAL=5
images:
  - name: rlps-server
    newName: registry.example.com/rlps-server   # your registry
    newTag: 0.1.0
  - name: rlps-worker
    newName: registry.example.com/rlps-worker
    newTag: 0.1.0
patches:
  - path: server.yaml
  - path: workers.yaml
