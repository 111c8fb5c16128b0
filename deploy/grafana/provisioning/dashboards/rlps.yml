# Loads every dashboard JSON in /var/lib/grafana/dashboards (deploy/grafana/dashboards).
apiVersion: 1
providers:
  - name: rlps
    folder: rlps
    type: file
    disableDeletion: true
    updateIntervalSeconds: 30
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards
      foldersFromFilesStructure: false
