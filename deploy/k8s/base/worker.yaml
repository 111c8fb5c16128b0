# Workers: a Deployment (kubectl scale). Each joins under its pod name, so a
# restarted container rejoins with the same id; a new pod joins as a new worker.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: rlps-worker
  labels:
    app.kubernetes.io/name: rlps-worker
    app.kubernetes.io/component: worker
spec:
  replicas: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: rlps-worker
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 1
      maxSurge: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: rlps-worker
        app.kubernetes.io/component: worker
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
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: worker
          image: rlps-worker
          args: ["worker"]
          env:
            - name: RLPS_SERVER
              value: rlps-server:50051
            - name: RLPS_NAME
              valueFrom: {fieldRef: {fieldPath: metadata.name}}
            - name: RLPS_METRICS_PORT
              value: "9100"
            - name: RLPS_ENV
              valueFrom: {configMapKeyRef: {name: rlps-config, key: RLPS_ENV}}
            - name: RLPS_NET
              valueFrom: {configMapKeyRef: {name: rlps-config, key: RLPS_NET}}
            - name: RLPS_ALGO
              valueFrom: {configMapKeyRef: {name: rlps-config, key: RLPS_ALGO}}
            - name: OMP_NUM_THREADS
              value: "1"
          ports:
            - name: metrics
              containerPort: 9100
          livenessProbe:
            httpGet:
              path: /metrics
              port: metrics
            initialDelaySeconds: 60
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            requests:
              cpu: 500m
              memory: 512Mi
            limits:
              cpu: "1"
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
---
# Headless Service over the workers' metrics (what a ServiceMonitor selects).
apiVersion: v1
kind: Service
metadata:
  name: rlps-worker-metrics
  labels:
    app.kubernetes.io/name: rlps-worker
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: rlps-worker
  ports:
    - name: metrics
      port: 9100
      targetPort: metrics
