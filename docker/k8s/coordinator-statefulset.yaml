# The coordinator: one replica, never more (its state is one SQLite
# database on the PersistentVolumeClaim made from volumeClaimTemplates).
# tests/deploy.rs starts the binary with exactly these args and env.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: portalfarm-coordinator
  labels:
    app.kubernetes.io/name: portalfarm
    app.kubernetes.io/component: coordinator
spec:
  replicas: 1
  serviceName: portalfarm-coordinator
  selector:
    matchLabels:
      app.kubernetes.io/name: portalfarm
      app.kubernetes.io/component: coordinator
  persistentVolumeClaimRetentionPolicy:
    whenDeleted: Retain
    whenScaled: Retain
  template:
    metadata:
      labels:
        app.kubernetes.io/name: portalfarm
        app.kubernetes.io/component: coordinator
    spec:
      # On SIGTERM the coordinator finishes in-flight requests, ends long
      # polls and event streams and flushes its database: usually 2 s, but
      # up to the header timeout (10 s) and its writes' drain (30 s) with
      # a stalled disk.
      terminationGracePeriodSeconds: 60
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: coordinator
          image: portalfarm:local
          imagePullPolicy: IfNotPresent
          # Frames of at most 2048x2048, two such films at once: the memory
          # limit below holds them (64 bytes a pixel, 537 MB) beside the
          # decoded-results budget (1 GiB) and the upload bodies' (256 MiB).
          # The defaults (8192x8192, 8.6 GB of films) would have a large job
          # killed for memory at every restart. Raise all three together.
          args:
            - coordinator
            - --max-pixels=4194304
            - --max-film-pixels=8388608
          env:
            - name: PORTALFARM_ADDR
              value: "0.0.0.0:8080"
            - name: PORTALFARM_DATA
              value: /data
            - name: PORTALFARM_TOKEN
              valueFrom:
                secretKeyRef:
                  name: portalfarm-tokens
                  key: client-token
            - name: PORTALFARM_WORKER_TOKEN
              valueFrom:
                secretKeyRef:
                  name: portalfarm-tokens
                  key: worker-token
            # Ended jobs are forgotten 30 days after they end, so the
            # 5Gi volume below does not fill with old films.
            - name: PORTALFARM_KEEP_FINISHED_SECS
              value: "2592000"
            - name: RUST_LOG
              value: info
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
          # Reopening a large database may take a while.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 60
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 3
          # Ready while its database is usable.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            requests:
              cpu: 250m
              memory: 512Mi
            limits:
              cpu: "1"
              memory: 3Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir: {}
  volumeClaimTemplates:
    - metadata:
        name: data
        labels:
          app.kubernetes.io/name: portalfarm
          app.kubernetes.io/component: coordinator
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 5Gi
