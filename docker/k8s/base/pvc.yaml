# Session-report store for issue #6, mounted at /var/lib/surgscene. The server has no
# --data-dir yet and writes nothing here; the claim is ready for when it does.
# ReadWriteMany because every replica mounts it; with a ReadWriteOnce-only storage class,
# run one replica (or turn the Deployment into a StatefulSet with volumeClaimTemplates).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: surgscene-reports
  labels:
    app.kubernetes.io/name: surgscene
    app.kubernetes.io/component: server
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 10Gi
