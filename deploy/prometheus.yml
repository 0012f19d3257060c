# Prometheus for deploy/docker-compose.yml: scrapes the RICE server (whichever
# profile runs, it answers to `rice` on the compose network) on its REST port.
# Useful queries: rice_queue_depth, rice_workers_busy / rice_workers_ready,
# histogram_quantile(0.95, sum by (le) (rate(rice_request_latency_seconds_bucket[5m]))).
global:
  scrape_interval: 5s
  evaluation_interval: 15s
scrape_configs:
  - job_name: rice
    metrics_path: /metrics
    static_configs:
      - targets: ["rice:8080"]
