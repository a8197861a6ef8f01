# fleetrl with Prometheus and Grafana. From the repository root:
#   FLEETRL_TOKEN=change-me FLEETRL_DISPATCHER=http://your-dispatcher/rebalancing \
#     docker compose -f deploy/docker-compose.yml up --build
# Grafana: http://localhost:3000 (admin / admin), dashboard "fleetrl".
services:
  fleetrl:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    environment:
      FLEETRL_TOKEN: ${FLEETRL_TOKEN:?set FLEETRL_TOKEN}
      FLEETRL_DISPATCHER: ${FLEETRL_DISPATCHER:-sim:chicago-loop}
      FLEETRL_UTC_OFFSET_MIN: ${FLEETRL_UTC_OFFSET_MIN:-0}
      RUST_LOG: info
    ports: ["8080:8080"]
    volumes: ["fleetrl-audit:/var/lib/fleetrl"]
    restart: unless-stopped
  prometheus:
    image: prom/prometheus:v2.53.0
    command: ["--config.file=/etc/prometheus/prometheus.yml"]
    volumes: ["./prometheus.yml:/etc/prometheus/prometheus.yml:ro"]
    ports: ["9090:9090"]
  grafana:
    image: grafana/grafana:11.1.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/fleetrl.json:/var/lib/grafana/dashboards/fleetrl.json:ro
    ports: ["3000:3000"]
volumes:
  fleetrl-audit: {}
