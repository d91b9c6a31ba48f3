apiVersion: v1
kind: Namespace
metadata:
  name: portalfarm
  labels:
    app.kubernetes.io/name: portalfarm
