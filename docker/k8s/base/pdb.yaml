# Voluntary disruptions (node drains, upgrades) keep at least one replica serving.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: surgscene
  labels:
    app.kubernetes.io/name: surgscene
    app.kubernetes.io/component: server
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: surgscene
      app.kubernetes.io/component: server
