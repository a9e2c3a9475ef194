# The LaserNet detection service: `lasernet serve` (REST on 8000, gRPC on 50051) over the shipped model.
# No `replicas`: the HorizontalPodAutoscaler (hpa.yaml) owns the count, and a replicas field here would
# reset it on every `kubectl apply`.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: lasernet
  labels:
    app.kubernetes.io/name: lasernet
    app.kubernetes.io/component: detector
    app.kubernetes.io/version: "0.1.0"
spec:
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: lasernet
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # A new pod must be ready (model loaded and warm) before an old one goes.
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: lasernet
        app.kubernetes.io/component: detector
      annotations:
        # For a Prometheus that discovers pods by these annotations (a prometheus-operator setup uses a
        # PodMonitor on the same port and path instead). With API keys on, /metrics needs one (README).
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # Longer than the preStop sleep plus the service's shutdown grace (LASERNET_SHUTDOWN_GRACE_S below):
      # on SIGTERM readiness turns false, in-flight detections get that grace to finish, then the process
      # exits 0 well before the kubelet's SIGKILL.
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      # No Docker-link variables: a Service named lasernet-grpc in the namespace would inject
      # LASERNET_GRPC_PORT=tcp://..., which the settings read as theirs and refuse at start-up.
      enableServiceLinks: false
      securityContext:
        # The image's user (Dockerfile: USER 10001:10001).
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: lasernet
          image: lasernet:0.1.0
          imagePullPolicy: IfNotPresent
          # Flags left out on purpose: every setting comes from the LASERNET_* variables below.
          args: ["serve"]
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
            - name: grpc
              containerPort: 50051
              protocol: TCP
          env:
            - name: LASERNET_HOST
              value: "0.0.0.0"
            - name: LASERNET_HTTP_PORT
              value: "8000"
            - name: LASERNET_GRPC_PORT
              value: "50051"
            - name: LASERNET_SHUTDOWN_GRACE_S
              value: "10"
            - name: LASERNET_LOG_LEVEL
              value: info
          resources:
            # requests = limits: the Guaranteed QoS class (with a static CPU manager, whole cores). The
            # service sizes onnxruntime's threads from the cgroup CPU limit, so 2 CPUs here = 2 threads.
            # Memory: the worst load at the default limits, measured with REST and gRPC together: 16 gRPC
            # streams of 8 MiB frames sent faster than detected, plus max_uploads (8) REST bodies of
            # max_body_bytes (32 MiB) held on their way in, peaked at 2029 MiB resident (the worse of two
            # servers 2047; BENCHMARKS.md "gRPC stream memory"), on a VM where the streams alone took 1832;
            # on another they took 1893, so about 2090 MiB there. Again on 2026-12-24 (model 0.9.3, another VM):
            # 2214 MiB, and 2268 with LASERNET_FLIP_AVERAGE=true. 2560Mi leaves 292-470 MiB for what that
            # load leaves out (valid JSON bodies decoded while others arrive: one decode peaks at 95 MiB;
            # chunked bodies, which grow to 1.4-1.6 x their bytes, about 100-150 MiB more: not measured).
            # LASERNET_SURROUND=true (four images a detection) took that load to 2528 MiB, 2182 without in
            # the same run, and more is likely (it timed some REST bodies out): give it 3Gi or more, or
            # lower LASERNET_MAX_IN_FLIGHT.
            requests:
              cpu: "2"
              memory: 2560Mi
            limits:
              cpu: "2"
              memory: 2560Mi
          # Ready only once the model is loaded and warmed up; the startup probe holds the liveness probe
          # off until then (up to 2 minutes for a big model on a slow node). With LASERNET_TLS_* set, add
          # `scheme: HTTPS` to each httpGet below (deploy/k8s/README.md, "Probes").
          startupProbe:
            httpGet:
              path: /v2/health/ready
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /v2/health/ready
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            # 503 once a detection has run past LASERNET_STUCK_DETECTION_S (60 s): a hung run keeps its slot
            # for good, and only a restart frees it.
            httpGet:
              path: /v2/health/live
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            # Endpoints, kube-proxy and load balancers stop routing to a terminating pod a few seconds after
            # it starts terminating; connections arriving meanwhile would be refused once the service has
            # drained. The kubelet sends SIGTERM after this sleep, so the service serves through it.
            preStop:
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            privileged: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            # The root file system is read-only; Python and onnxruntime may still want a scratch folder.
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
