# The coordinator's API and dashboard inside the cluster:
# http://portalfarm-coordinator:8080 (workers use this name). Expose it
# outside with an Ingress or `kubectl port-forward svc/portalfarm-coordinator 8080`.
apiVersion: v1
kind: Service
metadata:
  name: portalfarm-coordinator
  labels:
    app.kubernetes.io/name: portalfarm
    app.kubernetes.io/component: coordinator
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: portalfarm
    app.kubernetes.io/component: coordinator
  ports:
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
