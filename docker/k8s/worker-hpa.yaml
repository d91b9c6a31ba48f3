# Workers scale on CPU: a rendering worker uses all its CPUs, an idle one
# (waiting in a long poll for work) next to none.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: portalfarm-worker
  labels:
    app.kubernetes.io/name: portalfarm
    app.kubernetes.io/component: worker
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: portalfarm-worker
  minReplicas: 1
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Percent
          value: 100
          periodSeconds: 30
    # A job's last tiles keep few workers busy: wait before scaling down.
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
