# Workers: stateless, scaled by the HorizontalPodAutoscaler in
# worker-hpa.yaml (so no `replicas` here: `kubectl apply` would reset it).
# tests/deploy.rs starts the binary with exactly these args and env.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: portalfarm-worker
  labels:
    app.kubernetes.io/name: portalfarm
    app.kubernetes.io/component: worker
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: portalfarm
      app.kubernetes.io/component: worker
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 25%
      maxUnavailable: 25%
  template:
    metadata:
      labels:
        app.kubernetes.io/name: portalfarm
        app.kubernetes.io/component: worker
    spec:
      # On SIGTERM a worker gives its leases back at once (so its units are
      # leased again without waiting out the lease), then exits when the
      # tile it was rendering returns; a SIGKILL after this costs nothing
      # more, the leases being back already.
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: worker
          image: portalfarm:local
          imagePullPolicy: IfNotPresent
          # --threads defaults to the CPUs the container may use (its CPU limit).
          args: ["worker", "--name", "$(POD_NAME)"]
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: PORTALFARM_COORDINATOR
              value: http://portalfarm-coordinator:8080
            - name: PORTALFARM_WORKER_TOKEN
              valueFrom:
                secretKeyRef:
                  name: portalfarm-tokens
                  key: worker-token
            - name: RUST_LOG
              value: info
          # A worker has no HTTP port. Ready: its coordinator's /healthz
          # answers (what it needs to get work). Alive: the process runs and
          # is not stopped; deliberately not tied to the coordinator, so an
          # outage of the coordinator does not restart every worker (they
          # wait and re-register by themselves).
          readinessProbe:
            exec:
              command: ["portalfarm-healthcheck"]
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          livenessProbe:
            exec:
              command: ["portalfarm-healthcheck", "--alive"]
            periodSeconds: 30
            timeoutSeconds: 5
            failureThreshold: 3
          # The HPA scales on CPU relative to the request.
          resources:
            requests:
              cpu: "1"
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir: {}
