apiVersion: 1
providers:
  - name: gspl
    folder: gspl
    type: file
    disableDeletion: true
    options:
      path: /var/lib/grafana/dashboards
