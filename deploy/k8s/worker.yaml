# Training workers (SWEEP_ROLE=worker): claim queued runs from PostgreSQL and
# train them; they serve only /healthz, /readyz and /metrics (HTTP) and
# grpc.health.v1 (gRPC), none of which needs a token. Nothing secret crosses
# those ports, so they run without TLS: the image's SWEEP_TLS_* defaults are
# removed with `env -u`, and the kubelet's native gRPC probe (plaintext) can
# reach grpc.health.v1.
# gRPC health follows /readyz (it is NOT_SERVING while the database refuses
# writes, and at once on SIGTERM), so liveness allows a minute of that
# before a restart; a restarted worker resumes its runs from their checkpoints.
# Scaled by hpa.yaml (or keda/) on the queue depth.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: sweep-worker
  labels:
    app.kubernetes.io/name: sweep
    app.kubernetes.io/component: worker
    app.kubernetes.io/part-of: sweep
spec:
  # No replicas: the HorizontalPodAutoscaler owns the count (2 to 10).
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: sweep
      app.kubernetes.io/component: worker
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 1
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: sweep
        app.kubernetes.io/component: worker
        app.kubernetes.io/part-of: sweep
      annotations:
        # For a Prometheus that honours these (and feeds prometheus-adapter,
        # see hpa.yaml): every worker reports sweep_queue_depth.
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      serviceAccountName: sweep
      automountServiceAccountToken: false
      enableServiceLinks: false
      # SWEEP_GRACE_SECONDS (20) to checkpoint and hand runs back, plus margin.
      terminationGracePeriodSeconds: 40
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: sweep
          image: sweep:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["/usr/bin/env", "-u", "SWEEP_TLS_CERT", "-u", "SWEEP_TLS_KEY", "/usr/local/bin/sweep"]
          args: ["serve"]
          env:
            - name: SWEEP_ROLE
              value: worker
            - name: SWEEP_DB
              valueFrom:
                secretKeyRef:
                  name: sweep-db
                  key: SWEEP_DB
            - name: SWEEP_HTTP
              value: 0.0.0.0:8080
            - name: SWEEP_GRPC
              value: 0.0.0.0:50051
            - name: SWEEP_AUTH
              value: required
            # Only health and metrics are served: any Host may scrape them.
            - name: SWEEP_ALLOWED_HOSTS
              value: "*"
            # One training thread per CPU of the limit below.
            - name: SWEEP_WORKERS
              valueFrom:
                resourceFieldRef:
                  containerName: sweep
                  resource: limits.cpu
                  divisor: "1"
            - name: SWEEP_LOG_FORMAT
              value: json
            - name: SWEEP_GRACE_SECONDS
              value: "20"
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
            - name: grpc
              containerPort: 50051
              protocol: TCP
          # Migrations and the first connection to PostgreSQL may take a while.
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 6
          # Guaranteed QoS: training is CPU-bound and should not be throttled
          # below what SWEEP_WORKERS assumes.
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              cpu: "2"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            runAsUser: 10001
            runAsGroup: 10001
            capabilities:
              drop: ["ALL"]
            seccompProfile:
              type: RuntimeDefault
          volumeMounts:
            - name: tmp
              mountPath: /tmp
            - name: data
              mountPath: /data
      volumes:
        - name: tmp
          emptyDir:
            medium: Memory
            sizeLimit: 64Mi
        # The image's working directory; nothing is stored there with PostgreSQL.
        - name: data
          emptyDir:
            sizeLimit: 256Mi
