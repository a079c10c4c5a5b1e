# Scale on CPU: a query is CPU-bound (decode, inference, RANSAC), so CPU tracks load. 70 % of the request (2 cores)
# leaves headroom for a burst while a new pod starts (it is ready about a second after its container starts with
# the demo scenes; larger scenes take longer, see the Deployment's startupProbe).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: ascore
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: ascore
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
    scaleDown:
      # Scale down slowly: every removed pod drains, and a scale-up soon after costs a start.
      stabilizationWindowSeconds: 300
