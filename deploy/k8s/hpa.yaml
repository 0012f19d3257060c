# Scale on queue depth: rice_queue_depth (requests waiting for a worker, per pod), a
# gauge of service/metrics.py served at /metrics and offered to the HPA as a pods
# custom metric by the Prometheus adapter (rule in prometheus-adapter/values.yaml).
# CPU utilisation is the fallback: the HPA takes the larger proposal of the two, and
# keeps scaling on CPU when the custom metric is missing (it then never scales down
# on it). The custom-metric name here must be the rule's name.as (checked by tests).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: rice
  labels:
    app.kubernetes.io/name: rice
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: rice
  minReplicas: 1
  maxReplicas: 8
  metrics:
    - type: Pods
      pods:
        metric:
          name: rice_queue_depth
        target:
          # average waiting requests per pod (1 worker each): above ~2 a request
          # waits about two inference times, so add replicas (tune from benchmarks)
          type: AverageValue
          averageValue: "2"
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 80
  behavior:
    scaleUp:
      # a GPU pod takes minutes (node, image, model load): act on the first signal
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
