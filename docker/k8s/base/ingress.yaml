# TLS ends here; the pods speak plain HTTP inside the cluster. Example for ingress-nginx with a
# certificate in the Secret `surgscene-tls` (e.g. from cert-manager). Only the API is exposed:
# /metrics and the probes stay inside the cluster.
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: surgscene
  labels:
    app.kubernetes.io/name: surgscene
    app.kubernetes.io/component: server
  annotations:
    nginx.ingress.kubernetes.io/ssl-redirect: "true"
    # WebSockets: keep idle-looking streams open (the server pings every 15 s).
    nginx.ingress.kubernetes.io/proxy-read-timeout: "3600"
    nginx.ingress.kubernetes.io/proxy-send-timeout: "3600"
    # The server's own limit (max_body_bytes, 16 MiB) answers 413 with a JSON error.
    nginx.ingress.kubernetes.io/proxy-body-size: "17m"
    # Sticky sessions: a browser's stream, its HTTP calls and its watchers reach one replica.
    nginx.ingress.kubernetes.io/affinity: cookie
    nginx.ingress.kubernetes.io/session-cookie-name: surgscene-affinity
    nginx.ingress.kubernetes.io/session-cookie-max-age: "10800"
spec:
  ingressClassName: nginx
  tls:
    - hosts: ["surgscene.example.org"]
      secretName: surgscene-tls
  rules:
    - host: surgscene.example.org
      http:
        paths:
          - path: /v1
            pathType: Prefix
            backend:
              service:
                name: surgscene
                port:
                  name: http
          - path: /openapi.json
            pathType: Exact
            backend:
              service:
                name: surgscene
                port:
                  name: http
