# Helm values for prometheus-adapter (chart prometheus-community/prometheus-adapter): exposes
# the gauge surgscene_queue_depth of each pod as the Pods metric the HPA (hpa.yaml) reads.
#   helm install prometheus-adapter prometheus-community/prometheus-adapter -f prometheus-adapter-rules.yaml
# Check: kubectl get --raw "/apis/custom.metrics.k8s.io/v1beta1/namespaces/default/pods/*/surgscene_queue_depth"
prometheus:
  url: http://prometheus-operated.monitoring.svc
  port: 9090
rules:
  default: false
  custom:
    - seriesQuery: 'surgscene_queue_depth{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: "namespace"}
          pod: {resource: "pod"}
      name:
        matches: "^surgscene_queue_depth$"
        as: "surgscene_queue_depth"
      metricsQuery: 'max_over_time(<<.Series>>{<<.LabelMatchers>>}[1m])'
