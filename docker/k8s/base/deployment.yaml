# The surgscene server. API keys come from the Secret `surgscene-api-keys` (key `api-keys`, one
# key a line), created out of band:
#   kubectl create secret generic surgscene-api-keys --from-file=api-keys=./api-keys.txt
# The keys file is read once at start-up: after changing the Secret, `kubectl rollout restart
# deployment/surgscene` (docs/DEPLOY.md, "API keys").
apiVersion: apps/v1
kind: Deployment
metadata:
  name: surgscene
  labels:
    app.kubernetes.io/name: surgscene
    app.kubernetes.io/component: server
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: surgscene
      app.kubernetes.io/component: server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: surgscene
        app.kubernetes.io/component: server
    spec:
      # Longer than shutdown_grace_ms + the preStop sleep: open streams finish their queued
      # frames and close with 1001 before the kubelet kills the container.
      terminationGracePeriodSeconds: 45
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: surgscene
          image: surgscene:latest
          imagePullPolicy: IfNotPresent
          args: ["serve", "--log-format", "json"]
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
          env:
            - name: SURGSCENE_ADDR
              value: "0.0.0.0:8080"
            # Baked into the image; mount another weights folder here to serve another model.
            - name: SURGSCENE_WEIGHTS
              value: /opt/surgscene/weights
            - name: SURGSCENE_API_KEYS_FILE
              value: /etc/surgscene/keys/api-keys
            - name: SURGSCENE_WORKERS
              value: "1"
            - name: SURGSCENE_QUEUE_CAPACITY
              value: "64"
            - name: SURGSCENE_MAX_CONNECTIONS
              value: "256"
            # Session reports (SQLite) on the shared PVC mounted below, one folder per pod:
            # SQLite's WAL must not be shared between hosts. Older sessions are deleted.
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: SURGSCENE_DATA_DIR
              value: /var/lib/surgscene/$(POD_NAME)
            - name: SURGSCENE_RETAIN_DAYS
              value: "30"
          # The port opens only once the model is loaded; give a slow load up to 2 minutes.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 5
            failureThreshold: 24
          # 503 while draining, so a stopping pod leaves the Service before it closes sockets.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            # Let endpoints and the ingress drop this pod before SIGTERM starts the drain.
            preStop:
              exec:
                command: ["sleep", "5"]
          # One worker runs one batch at a time on all the cores it gets (rayon + candle's gemm):
          # requests = what one worker keeps busy; raise both with SURGSCENE_WORKERS.
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              cpu: "4"
              memory: 3Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: api-keys
              mountPath: /etc/surgscene/keys
              readOnly: true
            - name: reports
              mountPath: /var/lib/surgscene
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: api-keys
          secret:
            secretName: surgscene-api-keys
            defaultMode: 0440
        # Session-report store of issue #6 (the server does not write it yet).
        - name: reports
          persistentVolumeClaim:
            claimName: surgscene-reports
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
