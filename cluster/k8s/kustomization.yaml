# kubectl apply -k cluster/k8s    (after pushing the image to a registry your cluster pulls
# from and setting `images:` below to it)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: gallop
resources:
  - namespace.yaml
  - configmap.yaml
  - broker.yaml
  - learner.yaml
  - actor.yaml
  - deploy-agent.yaml
images:
  - name: gallop
    newName: gallop
    newTag: local
