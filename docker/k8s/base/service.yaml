# ClientIP affinity: a client's connections (its /v1/stream WebSocket and the HTTP calls and
# watchers that name the same session) land on one replica, which holds that session's state.
# Behind an Ingress the client IP is the controller's: affinity is then the ingress's job
# (ingress.yaml).
apiVersion: v1
kind: Service
metadata:
  name: surgscene
  labels:
    app.kubernetes.io/name: surgscene
    app.kubernetes.io/component: server
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: surgscene
    app.kubernetes.io/component: server
  ports:
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
  sessionAffinity: ClientIP
  sessionAffinityConfig:
    clientIP:
      timeoutSeconds: 10800
