# Development on kind/minikube: locally built images
#   docker build -f deploy/Dockerfile --target server -t rlps-server:dev .
#   docker build -f deploy/Dockerfile --target worker -t rlps-worker:dev .
#   kind load docker-image rlps-server:dev rlps-worker:dev   (or minikube image load ...)
# small requests, 3 CartPole workers.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: rlps-dev
resources:
  - ../../base
configMapGenerator:
  - name: rlps-config
    behavior: merge
    literals:
      - RLPS_BARRIER_TIMEOUT=20
images:
  - name: rlps-server
    newName: rlps-server
    newTag: dev
  - name: rlps-worker
    newName: rlps-worker
    newTag: dev
patches:
  - path: resources.yaml
