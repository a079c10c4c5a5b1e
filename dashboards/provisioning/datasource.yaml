# A Prometheus data source for the ascore dashboard: copy into Grafana's provisioning/datasources/ folder and set
# `url` to the Prometheus that scrapes the servers' /metrics (tests/prometheus_check.py writes such a scrape job).
apiVersion: 1
datasources:
  - name: Prometheus
    type: prometheus
    access: proxy
    url: http://127.0.0.1:9090
    isDefault: true
