# Prometheus for docker/compose.yaml: scrapes the surgscene server's /metrics.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: surgscene
    metrics_path: /metrics
    # /metrics is a protected route: send one of the server's API keys.
    authorization:
      type: Bearer
      credentials_file: /run/secrets/metrics_key
    static_configs:
      - targets: ["surgscene:8080"]
