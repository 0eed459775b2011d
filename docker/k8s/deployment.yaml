# freepush: the gRPC MPC server. Replicas share no state (each robot stream
# keeps its own warm start in the pod that serves it), so scale with
# `replicas` or an autoscaler; see README.md beside this file.
#
# It serves TLS with client certificates and bearer tokens, from two Secrets
# made beforehand (docker/README.md, "Security"):
#   kubectl create secret generic freepush-tls --from-file=tls.crt=certs/server.pem \
#     --from-file=tls.key=certs/server.key --from-file=ca.crt=certs/ca.pem \
#     --from-file=client.crt=certs/client.pem --from-file=client.key=certs/client.key
#   kubectl create secret generic freepush-tokens --from-file=tokens=certs/tokens
# (client.crt/.key: the certificate the exec probes show the server).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: freepush
  labels:
    app.kubernetes.io/name: freepush
    app.kubernetes.io/component: mpc-server
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: freepush
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # Start the new pod before stopping an old one: robots on a stopped pod
      # reconnect and need somewhere to go.
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: freepush
        app.kubernetes.io/component: mpc-server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
        # TLS with the same certificate and client CA as gRPC: the scrape
        # job needs tls_config (ca_file, cert_file, key_file).
        prometheus.io/scheme: https
    spec:
      # Streams are drained on SIGTERM; the preStop sleep lets endpoints and
      # balancers drop the pod first so no new stream lands on it.
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # The secret volumes' files belong to this group (mode 0440).
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: freepush
      containers:
        - name: freepush
          # Replace with your registry's copy of `docker build -f docker/Dockerfile -t freepush .`
          image: freepush:latest
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          env:
            - name: FREEPUSH_LISTEN
              value: "0.0.0.0:50051"
            - name: FREEPUSH_METRICS_LISTEN
              value: "0.0.0.0:9090"
            - name: FREEPUSH_LOG
              value: info
            - name: FREEPUSH_LOG_FORMAT
              value: json
            # One solver worker per requested CPU (rounded up), not one per
            # core of the node, which is what the server would otherwise see.
            - name: FREEPUSH_WORKERS
              valueFrom:
                resourceFieldRef:
                  containerName: freepush
                  resource: requests.cpu
                  divisor: "1"
            # Cap on concurrent robot streams per pod (the server's default
            # is 64); streams past it are refused with RESOURCE_EXHAUSTED.
            # - name: FREEPUSH_MAX_SESSIONS
            #   value: "16"
            # Streams get this long to finish after SIGTERM; keep 5 s preStop
            # + this below terminationGracePeriodSeconds.
            - name: FREEPUSH_DRAIN_TIMEOUT_S
              value: "10"
            # Who may connect: TLS, client certificates signed by ca.crt, and
            # a token from the tokens file (re-read on SIGHUP:
            # kubectl exec <pod> -- sh -c 'kill -HUP 1' after the Secret changed).
            - name: FREEPUSH_TLS_CERT
              value: /etc/freepush/tls/tls.crt
            - name: FREEPUSH_TLS_KEY
              value: /etc/freepush/tls/tls.key
            - name: FREEPUSH_TLS_CLIENT_CA
              value: /etc/freepush/tls/ca.crt
            - name: FREEPUSH_AUTH_TOKEN_FILE
              value: /etc/freepush/tokens/tokens
            # For the exec probes' `freepush health` (no token needed).
            - name: FREEPUSH_CLIENT_TLS_CA
              value: /etc/freepush/tls/ca.crt
            - name: FREEPUSH_CLIENT_TLS_CERT
              value: /etc/freepush/tls/client.crt
            - name: FREEPUSH_CLIENT_TLS_KEY
              value: /etc/freepush/tls/client.key
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9090
              protocol: TCP
          # Exec probes: `freepush health` makes the standard
          # grpc.health.v1.Health/Check over TLS with the probe's client
          # certificate (the kubelet's native gRPC probes cannot do TLS).
          startupProbe:
            exec:
              command: ["freepush", "health", "--server", "https://127.0.0.1:50051"]
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 30
          readinessProbe:
            exec:
              command: ["freepush", "health", "--server", "https://127.0.0.1:50051"]
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            exec:
              command: ["freepush", "health", "--server", "https://127.0.0.1:50051"]
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            preStop:
              exec:
                command: ["sleep", "5"]
          # Sizing: see docker/k8s/README.md ("Resources") and BENCHMARKS.md. No CPU
          # limit on purpose: CFS throttling would cost solves their deadline.
          resources:
            requests:
              cpu: "1"
              memory: 256Mi
            limits:
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
            - name: tls
              mountPath: /etc/freepush/tls
              readOnly: true
            - name: tokens
              mountPath: /etc/freepush/tokens
              readOnly: true
      volumes:
        - name: tmp
          emptyDir:
            medium: Memory
            sizeLimit: 16Mi
        - name: tls
          secret:
            secretName: freepush-tls
            defaultMode: 0440
        - name: tokens
          secret:
            secretName: freepush-tokens
            defaultMode: 0440
---
# Keep at least one pod through voluntary disruptions (node drains).
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: freepush
  labels:
    app.kubernetes.io/name: freepush
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: freepush
