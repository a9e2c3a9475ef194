# Both ports of the pods in-cluster. gRPC balances per connection here: a logger's long-lived stream
# stays on one pod (what it wants); many unary clients should open several connections or balance on
# the client side (see README.md).
apiVersion: v1
kind: Service
metadata:
  name: lasernet
  labels:
    app.kubernetes.io/name: lasernet
    app.kubernetes.io/component: detector
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: lasernet
  ports:
    - name: http
      port: 8000
      targetPort: http
      protocol: TCP
      appProtocol: http
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      # Lets gateways and meshes that read appProtocol (Gateway API, Istio, ...) speak HTTP/2 to it.
      appProtocol: grpc
