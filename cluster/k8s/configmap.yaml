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
