# Voluntary disruptions (node drains, upgrades) take one pod at a time.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: lasernet
  labels:
    app.kubernetes.io/name: lasernet
    app.kubernetes.io/component: detector
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: lasernet
  # A pod that never turned ready (e.g. a model that fails to load) must not block a drain.
  unhealthyPodEvictionPolicy: AlwaysAllow
