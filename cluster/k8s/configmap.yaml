# The run's config. It starts from a preset inside the image (/configs, see configs/ in the
# repository) and changes only what a cluster needs; edit it to pick another preset.
apiVersion: v1
kind: ConfigMap
metadata:
  name: gallop-config
  namespace: gallop
  labels:
    app.kubernetes.io/part-of: gallop
data:
  gallop.toml: |
    extends = "/configs/train/flat.toml"

    [actor]
    # Per actor pod: one process, one rollout thread.
    num_actors = 1

    [broker]
    # Registry versions kept besides the tagged ones.
    keep_versions = 64
  # `[security]`, merged over gallop.toml by every process (`--config gallop.toml --config
  # secure.toml`): TLS on every link, a token per role, signed snapshots. The files come
  # from the Secret `gallop-credentials` (see kustomization.yaml), each pod mounting only the
  # keys its role reads at /etc/gallop-secrets.
  secure.toml: |
    [security.tokens]
    actor = { file = "/etc/gallop-secrets/actor.token" }
    learner = { file = "/etc/gallop-secrets/learner.token" }
    deploy = { file = "/etc/gallop-secrets/deploy.token" }
    admin = { file = "/etc/gallop-secrets/admin.token" }

    [security.tls]
    ca = "/etc/gallop-secrets/ca.pem"
    cert = "/etc/gallop-secrets/broker.pem"
    key = "/etc/gallop-secrets/broker.key"

    [security.signing]
    key = { file = "/etc/gallop-secrets/signing.key" }
    trusted = ["/etc/gallop-secrets/signing.pub"]
