apiVersion: apps/v1
kind: Deployment
metadata:
  name: rlps-worker
spec:
  replicas: 8
  template:
    spec:
      affinity:
        podAntiAffinity:
          # one worker per node where there are enough nodes; never on the server's node if avoidable
          preferredDuringSchedulingIgnoredDuringExecution:
            - weight: 100
              podAffinityTerm:
                topologyKey: kubernetes.io/hostname
                labelSelector:
                  matchLabels:
                    app.kubernetes.io/name: rlps-worker
            - weight: 50
              podAffinityTerm:
                topologyKey: kubernetes.io/hostname
                labelSelector:
                  matchLabels:
                    app.kubernetes.io/name: rlps-server
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: rlps-worker
      containers:
        - name: worker
          imagePullPolicy: IfNotPresent
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {cpu: "2", memory: 2Gi}
