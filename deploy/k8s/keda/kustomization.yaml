# Optional: scale the workers with KEDA's postgresql scaler instead of the
# base's HorizontalPodAutoscaler. A kustomize Component: it adds the
# ScaledObject and removes the base's HPA (KEDA makes its own HPA, and two
# HPAs on one Deployment fight). Needs KEDA (its CRDs) in the cluster. Not in
# the base because ScaledObject and TriggerAuthentication are not core kinds.
# Use it from an overlay outside deploy/k8s (kustomize refuses an overlay
# inside its base's folder), e.g. overlays/sweep/kustomization.yaml:
#   apiVersion: kustomize.config.k8s.io/v1beta1
#   kind: Kustomization
#   namespace: sweep
#   resources: [../../deploy/k8s]
#   components: [../../deploy/k8s/keda]
# then: kubectl apply -k overlays/sweep
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
resources:
  - scaledobject.yaml
patches:
  - patch: |-
      $patch: delete
      apiVersion: autoscaling/v2
      kind: HorizontalPodAutoscaler
      metadata:
        name: sweep-worker
