# A node drain or upgrade evicts at most one pod at a time, so at least one replica serves throughout (minReplicas
# is 2).
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: ascore
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: ascore
