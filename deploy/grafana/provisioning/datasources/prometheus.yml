# Grafana data source for the compose deployment (profile "monitoring").
apiVersion: 1
datasources:
  - name: Prometheus
    uid: rlps-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 5s
