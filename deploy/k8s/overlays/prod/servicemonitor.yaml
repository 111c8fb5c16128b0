# Prometheus Operator: scrape the server and every worker (CRD monitoring.coreos.com/v1).
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: rlps
  labels:
    app.kubernetes.io/name: rlps
spec:
  selector:
    matchExpressions:
      - key: app.kubernetes.io/name
        operator: In
        values: [rlps-server, rlps-worker]
  endpoints:
    - port: metrics
      path: /metrics
      interval: 15s
