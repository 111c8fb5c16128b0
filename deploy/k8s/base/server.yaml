# The parameter server: exactly one replica (the barrier and the model live in
# one process); its checkpoints go to a PVC, and --resume makes a rescheduled
# pod continue from the latest one.
apiVersion: v1
kind: Service
metadata:
  name: rlps-server-headless
  labels:
    app.kubernetes.io/name: rlps-server
spec:
  clusterIP: None
  publishNotReadyAddresses: true
  selector:
    app.kubernetes.io/name: rlps-server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
    # The Session protocol on a plain TCP port (--session-port): the same messages
    # without gRPC's stack, offered at Join; a worker that cannot reach it uses gRPC.
    - name: session
      port: 50052
      targetPort: session
    - name: metrics
      port: 9100
      targetPort: metrics
---
# Workers connect to rlps-server:50051. (A ClusterIP pins a gRPC connection to
# one pod; there is only one.)
apiVersion: v1
kind: Service
metadata:
  name: rlps-server
  labels:
    app.kubernetes.io/name: rlps-server
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: rlps-server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
    # The Session protocol on a plain TCP port (--session-port): the same messages
    # without gRPC's stack, offered at Join; a worker that cannot reach it uses gRPC.
    - name: session
      port: 50052
      targetPort: session
    - name: metrics
      port: 9100
      targetPort: metrics
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: rlps-server
  labels:
    app.kubernetes.io/name: rlps-server
    app.kubernetes.io/component: parameter-server
spec:
  serviceName: rlps-server-headless
  replicas: 1
  podManagementPolicy: OrderedReady
  selector:
    matchLabels:
      app.kubernetes.io/name: rlps-server
  template:
    metadata:
      labels:
        app.kubernetes.io/name: rlps-server
        app.kubernetes.io/component: parameter-server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: server
          image: rlps-server
          args:
            - server
            - --checkpoint-dir
            - /var/lib/rlps/checkpoints
            - --resume
            - --round-log
            - /var/lib/rlps/checkpoints/rounds.jsonl
          env:
            - name: RLPS_HOST
              value: 0.0.0.0
            - name: RLPS_PORT
              value: "50051"
            - name: RLPS_SESSION_PORT
              value: "50052"
            - name: RLPS_METRICS_PORT
              value: "9100"
            - name: RLPS_WORKERS
              valueFrom: {configMapKeyRef: {name: rlps-config, key: RLPS_WORKERS}}
            - name: RLPS_MIN_WORKERS
              valueFrom: {configMapKeyRef: {name: rlps-config, key: RLPS_MIN_WORKERS}}
            - name: RLPS_BARRIER_TIMEOUT
              valueFrom: {configMapKeyRef: {name: rlps-config, key: RLPS_BARRIER_TIMEOUT}}
            - name: RLPS_AGGREGATOR
              valueFrom: {configMapKeyRef: {name: rlps-config, key: RLPS_AGGREGATOR}}
            - name: RLPS_MODE
              valueFrom: {configMapKeyRef: {name: rlps-config, key: RLPS_MODE}}
            - name: RLPS_SEED
              valueFrom: {configMapKeyRef: {name: rlps-config, key: RLPS_SEED}}
            - name: RLPS_CHECKPOINT_INTERVAL
              valueFrom: {configMapKeyRef: {name: rlps-config, key: RLPS_CHECKPOINT_INTERVAL}}
          ports:
            - name: grpc
              containerPort: 50051
            - name: session
              containerPort: 50052
            - name: metrics
              containerPort: 9100
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            timeoutSeconds: 3
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          resources:
            requests:
              cpu: 500m
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: checkpoints
              mountPath: /var/lib/rlps/checkpoints
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
  volumeClaimTemplates:
    - metadata:
        name: checkpoints
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 1Gi
