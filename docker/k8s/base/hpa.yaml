# Scales on surgscene_queue_depth (frames waiting for the model, per pod), a Pods metric that
# only exists in the custom metrics API with prometheus-adapter installed and configured with
# prometheus-adapter-rules.yaml, and Prometheus scraping the pods (servicemonitor.yaml).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: surgscene
  labels:
    app.kubernetes.io/name: surgscene
    app.kubernetes.io/component: server
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: surgscene
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Pods
      pods:
        metric:
          name: surgscene_queue_depth
        target:
          type: AverageValue
          # Half of max_batch (8): a standing backlog of one half batch per pod means add a pod.
          averageValue: "4"
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    # Slow to scale down: removing a pod closes its live streams (1001) and their clients
    # must reconnect.
    scaleDown:
      stabilizationWindowSeconds: 600
      policies:
        - type: Pods
          value: 1
          periodSeconds: 300
