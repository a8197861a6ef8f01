apiVersion: 1
providers:
  - name: fleetrl
    type: file
    options:
      path: /var/lib/grafana/dashboards
