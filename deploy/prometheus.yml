# Scrape config for fleetrl (docker-compose; for a host install, point targets at it).
global:
  scrape_interval: 15s
scrape_configs:
  - job_name: fleetrl
    metrics_path: /metrics
    static_configs:
      - targets: ["fleetrl:8080"]
