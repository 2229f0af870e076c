# GPU variant: the CUDA image (docker/Dockerfile.cuda) and one GPU per pod on GPU nodes.
# Needs the NVIDIA device plugin (or GPU operator). Note: `serve` still runs the model on
# the CPU (docs/DEPLOY.md, "GPU"); this overlay is ready for the device switch.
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
