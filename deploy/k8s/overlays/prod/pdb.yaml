# Voluntary disruptions (node drains) take at most two workers at a time.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: rlps-worker
spec:
  maxUnavailable: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: rlps-worker
