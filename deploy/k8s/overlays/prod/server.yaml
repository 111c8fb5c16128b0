apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: rlps-server
spec:
  template:
    spec:
      containers:
        - name: server
          imagePullPolicy: IfNotPresent
          resources:
            requests: {cpu: "2", memory: 4Gi}
            limits: {cpu: "4", memory: 8Gi}
  volumeClaimTemplates:
    - metadata:
        name: checkpoints
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 20Gi
