# Development on kind/minikube: a locally built image (kind load docker-image rlps:dev,
# or minikube image load rlps:dev), small requests, 3 CartPole workers.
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
  - name: rlps
    newName: rlps
    newTag: dev
patches:
  - path: resources.yaml
