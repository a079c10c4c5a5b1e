# Prometheus Operator scrapes /metrics on the Service's http port with the metrics token (the server refuses the
# scrape without it, since its labels name the scenes). dashboards/ascore.json reads these series.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: ascore
  labels:
    app.kubernetes.io/name: ascore
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: ascore
  endpoints:
    - port: http
      path: /metrics
      interval: 15s
      authorization:
        type: Bearer
        credentials:
          name: ascore-tokens
          key: metrics-token
