# Single machine: the server plus a Prometheus scraping its /metrics.
#   mkdir -p docker/secrets && openssl rand -hex 32 > docker/secrets/metrics_key.txt
#   cp docker/secrets/metrics_key.txt docker/secrets/api_keys.txt   # add client keys, one a line
#   chmod 644 docker/secrets/*.txt      # read by uid 10001 (server) and 65534 (prometheus)
#   docker compose -f docker/compose.yaml up -d --build
# docker/secrets/ is git-ignored and docker-ignored. See docs/DEPLOY.md.
name: surgscene

services:
  surgscene:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: surgscene:latest
    restart: unless-stopped
    ports:
      - "8080:8080"
    environment:
      SURGSCENE_ADDR: "0.0.0.0:8080"
      SURGSCENE_WEIGHTS: /opt/surgscene/weights
      SURGSCENE_API_KEYS_FILE: /run/secrets/api_keys
      SURGSCENE_LOG_FORMAT: json
      SURGSCENE_WORKERS: "1"
      # One camera on a box of its own: pin the compute workers and keep them awake between
      # frames (lower, steadier latency for both cores busy while a stream is live; docs/DEPLOY.md).
      # SURGSCENE_PIN_THREADS: "auto"
      # SURGSCENE_SPIN_MS: "100"
      SURGSCENE_QUEUE_CAPACITY: "64"
      SURGSCENE_DATA_DIR: /var/lib/surgscene
      SURGSCENE_RETAIN_DAYS: "30"
    secrets:
      - api_keys
    volumes:
      # The model: the repository's weights/ by default, any native weights folder with
      # WEIGHTS_DIR=/abs/path docker compose ... (read-only: the server never writes it).
      - type: bind
        source: ${WEIGHTS_DIR:-../weights}
        target: /opt/surgscene/weights
        read_only: true
      # Session-report store (SQLite under --data-dir; no frame pixels).
      - reports:/var/lib/surgscene
    read_only: true
    tmpfs:
      - /tmp
    cap_drop:
      - ALL
    security_opt:
      - no-new-privileges:true
    healthcheck:
      test: ["CMD", "curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:8080/readyz"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 30s
    # Longer than shutdown_grace_ms (10 s) so open streams finish their queued frames on stop.
    stop_grace_period: 20s

  prometheus:
    image: prom/prometheus:v3.5.0
    restart: unless-stopped
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
    ports:
      - "127.0.0.1:9090:9090"
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus-data:/prometheus
    secrets:
      - metrics_key
    depends_on:
      surgscene:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/ready"]
      interval: 15s
      timeout: 3s
      retries: 3

secrets:
  # All keys the server accepts, one a line (`#` comments allowed).
  api_keys:
    file: ./secrets/api_keys.txt
  # One of those keys, alone: /metrics needs a key like every protected route.
  metrics_key:
    file: ./secrets/metrics_key.txt

volumes:
  reports:
  prometheus-data:
