# ClusterIP Service for REST and gRPC. REST balances per request through it. gRPC
# multiplexes every call of a client over one HTTP/2 connection, which this L4
# Service pins to one pod: use the headless Service (service-grpc-headless.yaml) with
# client-side round_robin, or an HTTP/2-aware ingress/mesh that balances per request
# (appProtocol below tells it the port speaks cleartext HTTP/2). Clients that stay on
# this Service are rebalanced by RICE_GRPC_MAX_CONNECTION_AGE_S (ConfigMap).
apiVersion: v1
kind: Service
metadata:
  name: rice
  labels:
    app.kubernetes.io/name: rice
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: rice
    app.kubernetes.io/component: refiner
  ports:
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
      appProtocol: http
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
