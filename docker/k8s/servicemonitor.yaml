# For clusters with the prometheus-operator: scrape every pod's /metrics (a protected route)
# with one of the API keys, taken from the Secret `surgscene-metrics-key` (key `key`):
#   kubectl create secret generic surgscene-metrics-key --from-literal=key="$(head -n1 api-keys.txt)"
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: surgscene
  labels:
    app.kubernetes.io/name: surgscene
    app.kubernetes.io/component: server
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: surgscene
      app.kubernetes.io/component: server
  endpoints:
    - port: http
      path: /metrics
      interval: 15s
      authorization:
        type: Bearer
        credentials:
          name: surgscene-metrics-key
          key: key
