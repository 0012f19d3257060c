# Voluntary disruptions (node drains, cluster upgrades) take at most one pod at a
# time; each leaves through its drain (preStop + RICE_DRAIN_TIMEOUT_S). maxUnavailable
# rather than minAvailable, so that a single replica can still be evicted.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: rice
  labels:
    app.kubernetes.io/name: rice
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: rice
      app.kubernetes.io/component: refiner
