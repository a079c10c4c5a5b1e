# Stateless replicas of `ascore serve`, each serving the scenes built into the image (the Dockerfile copies models/
# into /scenes; build an image with your own scenes the same way, and roll it out as a new image tag).
#
# Scenes registered through the management API land in one replica's emptyDir only and are gone when that pod
# is: change scenes by rolling out an image, or share one ReadWriteMany volume between the replicas in place of
# the emptyDir and set ASCORE_STORE_POLL_INTERVAL_MS, so that every replica serves what any of them registered
# (README, "Servers sharing a scenes folder").
apiVersion: apps/v1
kind: Deployment
metadata:
  name: ascore
  labels:
    app.kubernetes.io/name: ascore
spec:
  # The HorizontalPodAutoscaler owns the count after the first apply.
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: ascore
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # A new pod is ready before an old one drains: capacity never drops during a rollout.
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: ascore
    spec:
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        # The image's user (Dockerfile: useradd --uid 10001).
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      # SIGTERM comes after the preStop hook (5 s) and the server then drains for ASCORE_DRAIN_TIMEOUT_MS (10 s)
      # and exits; the grace period, counted from the hook's start, is longer than both, so no request in flight
      # is cut by SIGKILL.
      terminationGracePeriodSeconds: 30
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: ascore
      initContainers:
        # The root filesystem is read-only, so the scenes folder (which the server writes: uploads, deletions) is
        # an emptyDir, seeded with the image's scenes.
        - name: seed-scenes
          image: ascore
          command: ["cp", "-R", "/scenes/.", "/var/lib/ascore/scenes/"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          resources:
            requests:
              cpu: 100m
              memory: 32Mi
            limits:
              memory: 32Mi
          volumeMounts:
            - name: scenes
              mountPath: /var/lib/ascore/scenes
      containers:
        - name: ascore
          image: ascore
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          ports:
            - name: http
              containerPort: 8080
            - name: grpc
              containerPort: 50051
          env:
            - name: ASCORE_LISTEN
              value: "0.0.0.0:8080"
            - name: ASCORE_GRPC_LISTEN
              value: "0.0.0.0:50051"
            - name: ASCORE_SCENES
              value: /var/lib/ascore/scenes
            # Pinned to the CPU request: without a CPU limit the process would see every core of the node.
            - name: ASCORE_WORKERS
              value: "2"
            - name: ASCORE_INFERENCE_THREADS
              value: "1"
            - name: ASCORE_DRAIN_TIMEOUT_MS
              value: "10000"
            # Behind an Ingress or a load balancer that rewrites the source address, every phone shares the proxy's
            # address, so the per-client bounds would throttle all of them together: apply them at the proxy.
            - name: ASCORE_MAX_CONNECTIONS_PER_CLIENT
              value: "0"
            - name: ASCORE_MAX_REQUESTS_PER_CLIENT
              value: "0"
            # The memory limit below holds the worst case: 8 bodies being received (8 x 32 MiB), 2 photos being
            # decoded at the pixel bound (2 x 16 MP x 4 bytes) and the scenes. A 12 MP phone photo is within it.
            - name: ASCORE_MAX_BODY_READS
              value: "8"
            - name: ASCORE_MAX_IMAGE_PIXELS
              value: "16000000"
            - name: ASCORE_ADMIN_TOKEN
              valueFrom:
                secretKeyRef:
                  name: ascore-tokens
                  key: admin-token
            - name: ASCORE_METRICS_TOKEN
              valueFrom:
                secretKeyRef:
                  name: ascore-tokens
                  key: metrics-token
            # Set the Secret's query-token key to require a bearer token on queries.
            - name: ASCORE_QUERY_TOKEN
              valueFrom:
                secretKeyRef:
                  name: ascore-tokens
                  key: query-token
                  optional: true
          resources:
            requests:
              cpu: "2"
              memory: 768Mi
            limits:
              memory: 768Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          # Scenes load before the port opens; a large scene set may take a while, hence the long start window
          # (60 x 2 s) before liveness takes over.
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
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
          # /readyz answers 503 once SIGTERM has come, so the pod leaves the Service's endpoints while it drains.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          lifecycle:
            # The endpoints controller and every node's proxy learn of the pod's termination a few seconds after it
            # begins; the server keeps accepting during that time, and only then gets SIGTERM.
            preStop:
              exec:
                command: ["sleep", "5"]
          volumeMounts:
            - name: scenes
              mountPath: /var/lib/ascore/scenes
      volumes:
        - name: scenes
          emptyDir:
            sizeLimit: 2Gi
