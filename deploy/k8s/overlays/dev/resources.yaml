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
            requests: {cpu: 100m, memory: 512Mi}
            limits: {cpu: "1", memory: 1Gi}
  volumeClaimTemplates:
    - metadata:
        name: checkpoints
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 256Mi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: rlps-worker
spec:
  replicas: 3
  template:
    spec:
      containers:
        - name: worker
          imagePullPolicy: IfNotPresent
          resources:
            requests: {cpu: 100m, memory: 384Mi}
            limits: {cpu: "1", memory: 768Mi}
