# kubectl apply -k docker/k8s/base   (CPU)  ·  kubectl apply -k docker/k8s/gpu   (GPU nodes)
# Not listed: ../servicemonitor.yaml (needs the prometheus-operator CRDs) and
# ../prometheus-adapter-rules.yaml (Helm values for prometheus-adapter). See docs/DEPLOY.md.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
  - pvc.yaml
  - ingress.yaml
images:
  - name: surgscene
    newName: surgscene
    newTag: latest
