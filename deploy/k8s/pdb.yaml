# Voluntary disruptions (node drains, upgrades): keep one API pod serving, and
# take at most one worker at a time (it checkpoints and hands its runs back
# within SWEEP_GRACE_SECONDS).
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: sweep-api
  labels:
    app.kubernetes.io/name: sweep
    app.kubernetes.io/component: api
    app.kubernetes.io/part-of: sweep
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: sweep
      app.kubernetes.io/component: api
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: sweep-worker
  labels:
    app.kubernetes.io/name: sweep
    app.kubernetes.io/component: worker
    app.kubernetes.io/part-of: sweep
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: sweep
      app.kubernetes.io/component: worker
