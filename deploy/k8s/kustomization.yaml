# kubectl apply -k deploy/k8s
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
# To require API keys, create the Secret (README.md) and uncomment:
# components:
#   - api-keys
images:
  - name: lasernet
    newName: lasernet
    newTag: 0.1.0
