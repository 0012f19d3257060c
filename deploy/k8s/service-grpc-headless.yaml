# Headless Service for gRPC client-side load balancing: its DNS name resolves to the
# IPs of the ready pods, and a client dialing
#   dns:///rice-grpc.<namespace>.svc.cluster.local:50051
# with the service config {"loadBalancingConfig": [{"round_robin": {}}]} spreads its
# calls over all of them (docs/deploy.md). Not-ready pods (loading, queue full,
# draining) drop out of DNS.
apiVersion: v1
kind: Service
metadata:
  name: rice-grpc
  labels:
    app.kubernetes.io/name: rice
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: rice
    app.kubernetes.io/component: refiner
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
