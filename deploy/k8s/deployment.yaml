# One replica = one GPU = one worker process holding the RICE networks, behind the
# pod's API process (REST :8080, gRPC :50051). Settings come from the ConfigMap
# rice-settings (RICE_* only); the API key, if any, from the optional Secret rice-api-key.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: rice
  labels:
    app.kubernetes.io/name: rice
    app.kubernetes.io/component: refiner
spec:
  # the HPA (hpa.yaml) owns the replica count; this is the count before it acts
  replicas: 1
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: rice
      app.kubernetes.io/component: refiner
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # a new pod must be ready before an old one goes; needs one spare GPU during a
      # rollout (set maxSurge 0, maxUnavailable 1 on a cluster without one)
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: rice
        app.kubernetes.io/component: refiner
      annotations:
        # for a Prometheus that discovers pods by annotation (the adapter rule needs
        # the series labelled with namespace and pod); see docs/deploy.md for PodMonitor
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # > preStop sleep (5) + RICE_DRAIN_TIMEOUT_S (20) + server shutdown (~10)
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      # the NVIDIA container runtime (made by the GPU Operator or nvidia-container-toolkit): it
      # mounts the driver into the container; without it torch sees no GPU
      runtimeClassName: nvidia
      affinity:
        nodeAffinity:
          # the image's torch is a CUDA 13.0 build: nodes with an NVIDIA driver >= 580 only (labels
          # of GPU Feature Discovery, part of the GPU Operator: cuda.driver-version.* in current
          # releases, cuda.driver.* in older ones; the terms are alternatives)
          requiredDuringSchedulingIgnoredDuringExecution:
            nodeSelectorTerms:
              - matchExpressions:
                  - key: nvidia.com/cuda.driver-version.major
                    operator: Gt
                    values: ["579"]
              - matchExpressions:
                  - key: nvidia.com/cuda.driver.major
                    operator: Gt
                    values: ["579"]
      tolerations:
        # GPU node pools are commonly tainted so that only GPU pods land there
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: rice
              app.kubernetes.io/component: refiner
      containers:
        - name: rice
          image: rice-service:gpu
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
            - name: grpc
              containerPort: 50051
              protocol: TCP
          envFrom:
            - configMapRef:
                name: rice-settings
          env:
            - name: RICE_API_KEY
              valueFrom:
                secretKeyRef:
                  name: rice-api-key
                  key: api-key
                  optional: true
          resources:
            requests:
              cpu: "4"
              memory: 8Gi
              nvidia.com/gpu: 1
            limits:
              memory: 16Gi
              nvidia.com/gpu: 1
          # model load: gRPC health turns SERVING once the worker has loaded the networks
          # (NOT_SERVING before); allowed 72 × 5 s = 360 s > RICE_LOAD_TIMEOUT_S (300)
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 72
          # in rotation only while workers are loaded, the queue is not full, not draining
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
            successThreshold: 1
          # the API process answers (REST and gRPC share its one event loop);
          # independent of model state, so a busy or draining pod is not killed
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            # let endpoint removal reach kube-proxy and clients before SIGTERM starts the drain
            preStop:
              sleep:
                seconds: 5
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
          emptyDir:
            sizeLimit: 1Gi
