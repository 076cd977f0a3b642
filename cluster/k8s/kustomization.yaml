# kubectl apply -k cluster/k8s    (after pushing the image to a registry your cluster pulls
# from and setting `images:` below to it)
#
# Secure by default (TLS, a token per role, signed snapshots: configmap.yaml's secure.toml).
# The credentials are a Secret you create once, from `gallop certs` and `gallop keygen`
# (the broker's certificate must name the Service):
#   gallop certs --out creds --san broker --san broker.gallop.svc.cluster.local
#   gallop keygen --out creds
#   kubectl -n gallop create secret generic gallop-credentials --from-file=creds --from-file=creds/tokens
# Each pod mounts only the keys its role reads.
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
