# One ClusterIP Service for both transports; put an Ingress or a LoadBalancer Service in front for phones.
# gRPC runs over long-lived HTTP/2 connections, which a Service balances per connection, not per call: clients with
# many calls should open several channels, or use an L7 proxy that balances gRPC calls.
apiVersion: v1
kind: Service
metadata:
  name: ascore
  labels:
    app.kubernetes.io/name: ascore
spec:
  selector:
    app.kubernetes.io/name: ascore
  ports:
    - name: http
      port: 8080
      targetPort: http
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
