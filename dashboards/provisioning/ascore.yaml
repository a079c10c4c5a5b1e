# Grafana provisioning (grafana.com/docs/grafana/latest/administration/provisioning): copy this file into Grafana's
# provisioning/dashboards/ folder and dashboards/ascore.json into `path`. The dashboard picks its Prometheus with
# its `datasource` variable (no data source is hard-coded); datasource.yaml beside this file provisions one.
apiVersion: 1
providers:
  - name: ascore
    folder: ascore
    type: file
    disableDeletion: false
    allowUiUpdates: true
    options:
      path: /var/lib/grafana/dashboards/ascore
      foldersFromFilesStructure: false
