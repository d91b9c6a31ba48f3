# kubectl apply -k docker/k8s   (after creating the Secret: see secret.example.yaml)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: portalfarm
labels:
  - pairs:
      app.kubernetes.io/part-of: portalfarm
resources:
  - namespace.yaml
  - coordinator-service.yaml
  - coordinator-statefulset.yaml
  - worker-deployment.yaml
  - worker-hpa.yaml
# Point at your registry: kustomize edit set image portalfarm=registry.example.com/portalfarm:0.1.0
images:
  - name: portalfarm
    newName: portalfarm
    newTag: local
