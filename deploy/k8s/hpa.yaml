# Workers scaled on the training queue: desired = ceil(sweep_queue_depth / 2),
# two queued runs per worker, between 2 and 10 workers.
#
# sweep_queue_depth is an External metric, so the cluster needs an external
# metrics API: Prometheus scraping the workers (see the prometheus.io/*
# annotations in worker.yaml) and prometheus-adapter with a rule such as
#   externalRules:
#     - seriesQuery: 'sweep_queue_depth{namespace!=""}'
#       resources: {overrides: {namespace: {resource: namespace}}}
#       name: {as: sweep_queue_depth}
#       metricsQuery: 'max(<<.Series>>{<<.LabelMatchers>>})'
# Every pod reports the same database-wide count, hence max, not sum. Check
# with: kubectl get --raw /apis/external.metrics.k8s.io/v1beta1/namespaces/sweep/sweep_queue_depth
# Without that API the HPA reports FailedGetExternalMetric and leaves the
# workers at their current count. KEDA instead of this file: keda/.
#
# The queue counts waiting runs only, so it falls as workers claim runs;
# scale-down is slow (15 min window, one pod per 5 min) so that busy workers
# are not stopped mid-run over and over (a stopped worker checkpoints and its
# runs go back to the queue).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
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
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: External
      external:
        metric:
          name: sweep_queue_depth
        target:
          type: AverageValue
          averageValue: "2"
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 60
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      stabilizationWindowSeconds: 900
      policies:
        - type: Pods
          value: 1
          periodSeconds: 300
