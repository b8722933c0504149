# KEDA: workers from the queued runs counted in PostgreSQL itself (no
# Prometheus needed): desired = ceil(queued / 2), 2 to 10 workers. The
# connection string is the base's Secret sweep-db (key SWEEP_DB). The same
# slow scale-down as the base's hpa.yaml.
apiVersion: keda.sh/v1alpha1
kind: TriggerAuthentication
metadata:
  name: sweep-postgres
  labels:
    app.kubernetes.io/name: sweep
    app.kubernetes.io/part-of: sweep
spec:
  secretTargetRef:
    - parameter: connection
      name: sweep-db
      key: SWEEP_DB
---
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: sweep-worker
  labels:
    app.kubernetes.io/name: sweep
    app.kubernetes.io/component: worker
    app.kubernetes.io/part-of: sweep
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: sweep-worker
  minReplicaCount: 2
  maxReplicaCount: 10
  pollingInterval: 30
  cooldownPeriod: 900
  advanced:
    horizontalPodAutoscalerConfig:
      behavior:
        scaleDown:
          stabilizationWindowSeconds: 900
          policies:
            - type: Pods
              value: 1
              periodSeconds: 300
  triggers:
    - type: postgresql
      metadata:
        query: "SELECT COUNT(*) FROM runs WHERE state = 'queued'"
        targetQueryValue: "2"
        activationTargetQueryValue: "0"
      authenticationRef:
        name: sweep-postgres
