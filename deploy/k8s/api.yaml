# The API node: REST, gRPC and the dashboard (SWEEP_ROLE=api trains nothing).
# Both ports are TLS (Secret sweep-tls) with tokens. The kubelet's native gRPC
# probe speaks plaintext only (it cannot do TLS before Kubernetes' gRPC probe
# gains a TLS mode), so these pods are probed over HTTPS instead: readiness on
# /readyz, liveness and start-up on /healthz (the kubelet does not verify the
# certificate). The workers, which serve only health and metrics, are probed
# with native gRPC probes (worker.yaml).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: sweep-api
  labels:
    app.kubernetes.io/name: sweep
    app.kubernetes.io/component: api
    app.kubernetes.io/part-of: sweep
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: sweep
      app.kubernetes.io/component: api
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: sweep
        app.kubernetes.io/component: api
        app.kubernetes.io/part-of: sweep
    spec:
      serviceAccountName: sweep
      automountServiceAccountToken: false
      enableServiceLinks: false
      # SWEEP_GRACE_SECONDS (20) to drain, plus margin.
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
          args: ["serve"]
          env:
            - name: SWEEP_ROLE
              value: api
            - name: SWEEP_DB
              valueFrom:
                secretKeyRef:
                  name: sweep-db
                  key: SWEEP_DB
            - name: SWEEP_HTTP
              value: 0.0.0.0:8443
            - name: SWEEP_GRPC
              value: 0.0.0.0:50051
            - name: SWEEP_AUTH
              value: required
            - name: SWEEP_TLS_CERT
              value: /etc/sweep/tls/tls.crt
            - name: SWEEP_TLS_KEY
              value: /etc/sweep/tls/tls.key
            # CHANGE-ME: the host names clients use for the REST port.
            - name: SWEEP_ALLOWED_HOSTS
              value: sweep.example.org
            - name: SWEEP_LOG_FORMAT
              value: json
            - name: SWEEP_GRACE_SECONDS
              value: "20"
          ports:
            - name: https
              containerPort: 8443
              protocol: TCP
            - name: grpc
              containerPort: 50051
              protocol: TCP
          startupProbe:
            httpGet:
              path: /healthz
              port: https
              scheme: HTTPS
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /readyz
              port: https
              scheme: HTTPS
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: https
              scheme: HTTPS
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          resources:
            requests:
              cpu: 500m
              memory: 256Mi
            limits:
              cpu: "2"
              memory: 1Gi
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
            - name: tls
              mountPath: /etc/sweep/tls
              readOnly: true
            - name: tmp
              mountPath: /tmp
            - name: data
              mountPath: /data
      volumes:
        - name: tls
          secret:
            secretName: sweep-tls
            defaultMode: 288 # 0440: owner and group (fsGroup 10001) read
        - name: tmp
          emptyDir:
            medium: Memory
            sizeLimit: 64Mi
        # The image's working directory; nothing is stored there with PostgreSQL.
        - name: data
          emptyDir:
            sizeLimit: 256Mi
---
# REST (and the dashboard) on https, gRPC on grpc, both TLS. Expose it with a
# LoadBalancer or a TLS-passthrough ingress in an overlay. Any API pod may
# answer any request: the dashboard's CSRF key is derived from the database,
# the same in every pod. (ClientIP affinity only keeps a browser's SSE feed
# on one pod.)
apiVersion: v1
kind: Service
metadata:
  name: sweep-api
  labels:
    app.kubernetes.io/name: sweep
    app.kubernetes.io/component: api
    app.kubernetes.io/part-of: sweep
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: sweep
    app.kubernetes.io/component: api
  sessionAffinity: ClientIP
  ports:
    - name: https
      port: 8443
      targetPort: https
      protocol: TCP
      appProtocol: https
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
