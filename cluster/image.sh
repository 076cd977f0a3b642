#!/usr/bin/env bash
# Builds the `gallop:<version>` and `gallop:local` images from the release binary, with no
# registry and no base image: FROM scratch, holding the binary, the shared libraries `ldd`
# lists for it, the configs (the URDF among them) and empty data folders owned by the
# non-root user the containers run as.
#
#   cargo build --release && cluster/image.sh        # or: cluster/image.sh path/to/gallop
#
# The GPU learner's variant, `gallop:<version>-gpu` and `gallop:gpu`, from a `--features gpu`
# build: the same, plus the Vulkan loader, libglvnd and the X11 client libraries NVIDIA's
# Vulkan ICD (libGLX_nvidia) links against (Debian packages, fetched with `apt-get download`,
# no root needed); the NVIDIA container runtime mounts the driver and its ICD into the
# container (NVIDIA_DRIVER_CAPABILITIES asks for them).
#
#   cargo build --release --features gpu && cluster/image.sh --gpu
#
# Prints the image tags. No shell inside: health checks run `gallop health URL`.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
gpu=""
if [ "${1:-}" = "--gpu" ]; then gpu=1; shift; fi
bin="${1:-$root/target/release/gallop}"
[ -x "$bin" ] || { echo "image.sh: $bin not found; run cargo build --release${gpu:+ --features gpu} first" >&2; exit 1; }
version="$("$bin" --version | awk '{print $2}')"
uid=10001
tags=(-t "gallop:$version" -t gallop:local)
env_gpu=""
if [ -n "$gpu" ]; then
  tags=(-t "gallop:$version-gpu" -t gallop:gpu)
  # The binary must hold the Vulkan device: a CPU-only build says so at `learner.device`.
  "$bin" devices --no-open | grep -qx vulkan || { echo "image.sh --gpu: $bin was built without --features gpu" >&2; exit 1; }
  env_gpu="ENV NVIDIA_VISIBLE_DEVICES=all NVIDIA_DRIVER_CAPABILITIES=compute,graphics,utility"
fi

ctx="$(mktemp -d)"
trap 'rm -rf "$ctx"' EXIT
mkdir -p "$ctx/rootfs/usr/local/bin" "$ctx/data/registry" "$ctx/data/run" "$ctx/tmp" "$ctx/secrets"
cp "$bin" "$ctx/rootfs/usr/local/bin/gallop"
strip "$ctx/rootfs/usr/local/bin/gallop" 2>/dev/null || true
# Every shared library the binary loads, at the path the dynamic loader looks for it.
ldd "$bin" | awk '/=> \//{print $3} /^\t\//{print $1}' | sort -u | while read -r lib; do
  mkdir -p "$ctx/rootfs$(dirname "$lib")"
  cp -L "$lib" "$ctx/rootfs$lib"
done
cp -r "$root/configs" "$ctx/rootfs/configs"
if [ -n "$gpu" ]; then
  # wgpu opens libvulkan.so.1 at run time (ldd does not list it); NVIDIA's Vulkan ICD,
  # libGLX_nvidia, needs libglvnd's dispatch library and the X11 client libraries (without
  # libXext the loader ignores the ICD). From Debian, cached under target/.
  pkgs=(libvulkan1 libglvnd0 libx11-6 libxext6 libxcb1 libxau6 libxdmcp6 libbsd0 libmd0)
  debs="$root/target/gpu-debs"
  mkdir -p "$debs"
  if [ "$(ls "$debs"/*.deb 2>/dev/null | wc -l)" -lt ${#pkgs[@]} ]; then
    lists="$debs/lists"
    mkdir -p "$lists/partial"
    o=(-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists="$lists")
    apt-get "${o[@]}" update -qq >/dev/null
    (cd "$debs" && apt-get "${o[@]}" download -qq "${pkgs[@]}")
  fi
  for deb in "$debs"/*.deb; do dpkg -x "$deb" "$ctx/rootfs"; done
  rm -rf "$ctx/rootfs/usr/share/doc"
fi
# The user the containers run as (a name for tools that print one; the id is what counts).
mkdir -p "$ctx/rootfs/etc"
printf 'root:x:0:0::/:/sbin/nologin\ngallop:x:%s:%s::/data:/sbin/nologin\n' "$uid" "$uid" > "$ctx/rootfs/etc/passwd"
printf 'root:x:0:\ngallop:x:%s:\n' "$uid" > "$ctx/rootfs/etc/group"
cat > "$ctx/Dockerfile" <<DOCKERFILE
FROM scratch
# Binary, libraries and configs belong to root (read-only to the process); only the data
# folders (named volumes start as copies of them), /secrets (compose's "secrets" volume, which
# the cluster fills on its first start) and /tmp belong to the user.
COPY rootfs/ /
COPY --chown=$uid:$uid data/ /data/
COPY --chown=$uid:$uid secrets/ /secrets/
COPY --chown=$uid:$uid tmp/ /tmp/
USER $uid:$uid
WORKDIR /data
ENV GALLOP_LOG=info
$env_gpu
ENTRYPOINT ["/usr/local/bin/gallop"]
CMD ["--help"]
LABEL org.opencontainers.image.title="gallop" org.opencontainers.image.version="$version"
DOCKERFILE
docker build -q "${tags[@]}" "$ctx" >"$ctx/build.log" 2>&1 || { cat "$ctx/build.log" >&2; exit 1; }
echo "${tags[1]} ${tags[3]} ($(docker image inspect -f '{{.Size}}' "${tags[3]}" | awk '{printf "%.1f MB", $1/1e6}'))"
