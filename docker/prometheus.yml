# Prometheus for docker/compose.yaml: scrapes the seeq service's metrics listener (metrics_addr, port 9464).
global:
  scrape_interval: 5s
  evaluation_interval: 5s

scrape_configs:
  - job_name: seeq
    scrape_interval: 5s
    metrics_path: /metrics
    static_configs:
      - targets: ["seeq:9464"]
