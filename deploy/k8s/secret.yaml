# TEMPLATE: every value here is a placeholder (CHANGE-ME). Replace them before
# the first apply, or better, create the Secrets out of band and remove this
# file from kustomization.yaml (a later `kubectl apply -k` would otherwise
# overwrite the real values with these):
#   kubectl -n sweep create secret generic sweep-db \
#     --from-literal=SWEEP_DB='postgres://sweep:PASSWORD@HOST:5432/sweep?sslmode=require'
#   kubectl -n sweep create secret tls sweep-tls --cert=server.pem --key=server.key
# sweep-db is read by both roles (secretKeyRef SWEEP_DB) and, with KEDA, by the
# postgresql scaler (keda/). sweep-tls is mounted by the API pods only.
apiVersion: v1
kind: Secret
metadata:
  name: sweep-db
  labels:
    app.kubernetes.io/name: sweep
    app.kubernetes.io/part-of: sweep
type: Opaque
stringData:
  # A password with URL-special characters must be percent-encoded.
  SWEEP_DB: "postgres://sweep:CHANGE-ME@postgres.CHANGE-ME.svc:5432/sweep?sslmode=require"
---
apiVersion: v1
kind: Secret
metadata:
  name: sweep-tls
  labels:
    app.kubernetes.io/name: sweep
    app.kubernetes.io/part-of: sweep
type: kubernetes.io/tls
stringData:
  # The server's PEM certificate chain and its private key; sweep refuses to
  # start with these placeholders (it checks the pair at start-up).
  tls.crt: |
    CHANGE-ME: -----BEGIN CERTIFICATE----- ... -----END CERTIFICATE-----
  tls.key: |
    CHANGE-ME: -----BEGIN PRIVATE KEY----- ... -----END PRIVATE KEY-----
