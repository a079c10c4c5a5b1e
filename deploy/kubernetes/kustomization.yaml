# The ascore server on Kubernetes: `kubectl apply -k deploy/kubernetes` (README, "Kubernetes").
#
# Before applying: push the image (`docker build -t REGISTRY/ascore:TAG .`) and point `images` below at it, and
# create the tokens' Secret (the Deployment reads it; it is not in this folder so that no token is ever committed):
#
#   kubectl create secret generic ascore-tokens \
#     --from-literal=admin-token="$(openssl rand -hex 24)" --from-literal=metrics-token="$(openssl rand -hex 24)"
#
# tests/kubernetes_check.py validates every file listed here against the Kubernetes schemas (and the ServiceMonitor
# against prometheus-operator's), and runs the Deployment's container settings against a real `ascore serve`.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/name: ascore
    includeSelectors: false
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
  - servicemonitor.yaml
images:
  - name: ascore
    newName: ascore
    newTag: 0.1.0
