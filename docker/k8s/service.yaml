# ClusterIP Service: one stable address for the gRPC port and the metrics port.
# kube-proxy balances TCP connections, not gRPC streams: see README.md.
apiVersion: v1
kind: Service
metadata:
  name: freepush
  labels:
    app.kubernetes.io/name: freepush
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: freepush
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      # gRPC over TLS, ended by the server itself (not kubernetes.io/h2c:
      # it is not cleartext), so L7 balancers must pass it through as TCP.
    - name: metrics
      port: 9090
      targetPort: metrics
      protocol: TCP
      appProtocol: https
---
# Headless Service: DNS returns every ready pod's address, for gRPC clients
# that balance themselves (e.g. target dns:///freepush-headless:50051 with
# the round_robin policy) and for L7 proxies that want the endpoints.
apiVersion: v1
kind: Service
metadata:
  name: freepush-headless
  labels:
    app.kubernetes.io/name: freepush
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: freepush
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
