# GPU variant: the CUDA image (docker/Dockerfile.cuda) and one GPU per pod on GPU nodes.
# Needs the NVIDIA device plugin (or GPU operator). The image serves on the pod's GPU
# (SURGSCENE_DEVICE=cuda in docker/Dockerfile.cuda; docs/DEPLOY.md, "GPU").
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../base
images:
  - name: surgscene
    newName: surgscene
    newTag: cuda
patches:
  - path: deployment-gpu.yaml
    target:
      kind: Deployment
      name: surgscene
