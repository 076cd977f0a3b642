# The learner on a GPU, layered over compose.yaml (the actors stay on the CPU):
#
#   cargo build --release --features gpu && cluster/image.sh --gpu   # gallop:gpu
#   docker-compose -f compose.yaml -f cluster/compose.gpu.yaml up
#
# Needs the NVIDIA container toolkit on the host. The learner asks for one GPU with the
# graphics capability besides compute: burn's Vulkan backend loads NVIDIA's Vulkan ICD, which
# the runtime mounts only for `graphics`. configs/cluster/gpu.toml sets learner.device =
# "vulkan"; `docker-compose run --rm --no-deps learner devices` says whether the adapter opens.
services:
  learner:
    image: ${GALLOP_GPU_IMAGE:-gallop:gpu}
    command: ["learner", "--broker", "https://broker:50051", "--config", "/configs/${GALLOP_CONFIG:-train/flat.toml}", "--config", "/configs/cluster/secure.toml", "--config", "/configs/cluster/gpu.toml", "--run-dir", "/data/run", "--auto-resume", "--metrics-listen", "0.0.0.0:9100"]
    environment:
      GALLOP_LOG: ${GALLOP_LOG:-info}
      NVIDIA_DRIVER_CAPABILITIES: compute,graphics,utility
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu, compute, graphics, utility]
