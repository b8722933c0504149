# sweep needs nothing from the Kubernetes API: its pods mount no token.
apiVersion: v1
kind: ServiceAccount
metadata:
  name: sweep
  labels:
    app.kubernetes.io/name: sweep
    app.kubernetes.io/part-of: sweep
automountServiceAccountToken: false
