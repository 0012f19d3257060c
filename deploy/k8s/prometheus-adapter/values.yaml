# Values for the prometheus-community/prometheus-adapter Helm chart: exposes the
# service's queue depth as the pods custom metric rice_queue_depth that hpa.yaml
# scales on.
#   helm install prometheus-adapter prometheus-community/prometheus-adapter \
#     -n monitoring -f deploy/k8s/prometheus-adapter/values.yaml
# Without Helm, the list under rules.custom is the adapter's config file `rules:` list.
# Point prometheus.url/port at your Prometheus; it must scrape the rice pods with
# `namespace` and `pod` labels (annotation discovery or a PodMonitor, docs/deploy.md).
prometheus:
  url: http://prometheus-operated.monitoring.svc
  port: 9090
rules:
  default: false
  custom:
    - seriesQuery: 'rice_queue_depth{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: "namespace"}
          pod: {resource: "pod"}
      name:
        matches: "^rice_queue_depth$"
        as: "rice_queue_depth"
      # mean over the last minute: a burst of one scrape does not add a GPU
      metricsQuery: 'avg(avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m])) by (<<.GroupBy>>)'
