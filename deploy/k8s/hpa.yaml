# Scale on CPU: a detection is CPU-bound, and each pod's threads match its CPU limit, so utilisation
# tracks load directly. At least 2 pods, so a restart or a node drain never leaves the service empty.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: lasernet
  labels:
    app.kubernetes.io/name: lasernet
    app.kubernetes.io/component: detector
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: lasernet
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      # A new pod pays a model load and warm-up: do not give pods back on a short lull.
      stabilizationWindowSeconds: 300
      policies:
        - type: Percent
          value: 50
          periodSeconds: 60
