# kubectl apply -k deploy/k8s   (or: kustomize build deploy/k8s)
# Set the image you pushed:  kustomize edit set image rice-service=REGISTRY/rice-service:TAG
# and the namespace with `namespace:` below or `kubectl -n`. The Prometheus adapter's
# rule is not part of this app: install it with prometheus-adapter/values.yaml.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - configmap.yaml
  - deployment.yaml
  - service.yaml
  - service-grpc-headless.yaml
  - hpa.yaml
  - pdb.yaml
images:
  - name: rice-service
    newTag: gpu
