# EXAMPLE ONLY - PLACEHOLDER VALUES. Not part of kustomization.yaml, so that
# `kubectl apply -k` never deploys these. Create the real Secret once,
# before the first `kubectl apply -k docker/k8s`:
#
#   kubectl create namespace portalfarm
#   kubectl -n portalfarm create secret generic portalfarm-tokens \
#     --from-literal=client-token="$(openssl rand -hex 32)" \
#     --from-literal=worker-token="$(openssl rand -hex 32)"
#
# or copy this file, replace both values (two different secrets) and
# `kubectl apply -f` the copy. Never commit real tokens.
apiVersion: v1
kind: Secret
metadata:
  name: portalfarm-tokens
  namespace: portalfarm
  labels:
    app.kubernetes.io/name: portalfarm
type: Opaque
stringData:
  # Bearer token of the client API (/v1/jobs...): submit, dashboard, scripts.
  client-token: REPLACE-ME-client-token
  # Bearer token of the worker API (/v1/worker/...); must differ from client-token.
  worker-token: REPLACE-ME-worker-token
