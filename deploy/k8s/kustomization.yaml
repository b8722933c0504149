# sweep on Kubernetes: the base. Namespace-less; apply it into a namespace:
#   kubectl create namespace sweep
#   kubectl -n sweep apply -k deploy/k8s
# Workers autoscale with hpa.yaml (External metric sweep_queue_depth, needs
# prometheus-adapter); keda/ is an optional Component that swaps it for KEDA.
# Before the first apply, replace the placeholders in secret.yaml (or create
# the two Secrets yourself and drop secret.yaml from this list), the image
# (`kustomize edit set image sweep=REGISTRY/sweep:TAG` in an overlay) and
# SWEEP_ALLOWED_HOSTS in api.yaml. README.md beside this file has the rest.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - serviceaccount.yaml
  - secret.yaml
  - api.yaml
  - worker.yaml
  - pdb.yaml
  - hpa.yaml
