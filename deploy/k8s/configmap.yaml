# Service settings: every key is a RICE_* field of service/config.py (checked by
# tests/test_deploy.py). The Deployment loads them all with envFrom; change a value
# here, then `kubectl rollout restart deployment/rice` (settings are read at start).
apiVersion: v1
kind: ConfigMap
metadata:
  name: rice-settings
  labels:
    app.kubernetes.io/name: rice
data:
  # one GPU per pod (the Deployment requests nvidia.com/gpu: 1): the device plugin maps
  # it to cuda:0; naming it fails loudly instead of falling back to CPU like "auto".
  RICE_DEVICES: "cuda:0"
  RICE_WORKERS_PER_DEVICE: "1"
  # requests waiting per pod; /readyz turns 503 while it is full (traffic goes elsewhere),
  # the HPA scales on its depth (rice_queue_depth) long before that.
  RICE_QUEUE_SIZE: "16"
  RICE_LOAD_TIMEOUT_S: "300"
  # SIGTERM → readiness off, queued/running work may finish for this long; the pod's
  # terminationGracePeriodSeconds (45) covers preStop (5) + this + shutdown (~10).
  RICE_DRAIN_TIMEOUT_S: "20"
  # gRPC behind a plain (L4) Service: connections are closed after this age so clients
  # reconnect and spread over new replicas (see docs/deploy.md, gRPC load balancing).
  RICE_GRPC_MAX_CONNECTION_AGE_S: "60"
  RICE_GRPC_MAX_CONNECTION_AGE_GRACE_S: "20"
  # kubelet probes carry no API key: keep the probes public when RICE_API_KEY is set.
  RICE_PUBLIC_PROBES: "true"
  RICE_LOG_FORMAT: "json"
  RICE_LOG_LEVEL: "info"
