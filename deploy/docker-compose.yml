# RICE on one box, with a Prometheus scraping it (docs/deploy.md).
#   GPU box:      docker compose -f deploy/docker-compose.yml --profile gpu up -d --build
#   no GPU:       docker compose -f deploy/docker-compose.yml --profile cpu up -d --build
# Pick one profile: both publish 8080 (REST) and 50051 (gRPC) and answer to the name
# `rice` on the compose network, which is what prometheus.yml scrapes. Prometheus
# (no profile) always runs, on http://localhost:9090.
# Configuration: RICE_* variables only (service/config.py; checked by tests/test_deploy.py).
# RICE_API_KEY is passed through from your shell when it is set there.
name: rice

x-rice-env: &rice-env
  RICE_LOG_FORMAT: json
  RICE_QUEUE_SIZE: "16"
  RICE_DRAIN_TIMEOUT_S: "20"
  RICE_API_KEY:

x-rice: &rice
  restart: unless-stopped
  ports:
    - "8080:8080"
    - "50051:50051"
  # SIGTERM starts the drain (RICE_DRAIN_TIMEOUT_S) and the server needs a few
  # seconds more to close; Docker's default of 10 s would cut it short.
  stop_signal: SIGTERM
  stop_grace_period: 40s
  # health: the image's HEALTHCHECK (GET /healthz); readiness is GET /readyz
  networks:
    default:
      aliases: [rice]

services:
  rice-gpu:
    <<: *rice
    profiles: [gpu]
    image: rice-service:gpu
    build:
      context: ..
      dockerfile: Dockerfile
      target: gpu
    environment:
      <<: *rice-env
      # one worker per visible GPU; a CPU fallback is logged as a warning with its reason (the
      # image needs an NVIDIA driver >= 580 on the host: docker refuses to start it on older ones)
      RICE_DEVICES: auto
      RICE_WORKERS_PER_DEVICE: "1"
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: all
              capabilities: [gpu]

  rice-cpu:
    <<: *rice
    profiles: [cpu]
    image: rice-service:cpu
    build:
      context: ..
      dockerfile: Dockerfile
      target: cpu
    environment:
      <<: *rice-env
      RICE_DEVICES: cpu
      # two CPU workers sharing the cores (torch threads = cores / workers)
      RICE_WORKERS_PER_DEVICE: "2"

  prometheus:
    image: prom/prometheus:v3.0.1
    restart: unless-stopped
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
    ports:
      - "9090:9090"
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus-data:/prometheus

volumes:
  prometheus-data:
