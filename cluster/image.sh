#!/usr/bin/env bash
# Builds the `gallop:<version>` and `gallop:local` images from the release binary, with no
# registry and no base image: FROM scratch, holding the binary, the shared libraries `ldd`
# lists for it, the configs (the URDF among them) and empty data folders owned by the
# non-root user the containers run as.
#
#   cargo build --release && cluster/image.sh        # or: cluster/image.sh path/to/gallop
#
# Prints the image tags. No shell inside: health checks run `gallop health URL`.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
bin="${1:-$root/target/release/gallop}"
[ -x "$bin" ] || { echo "image.sh: $bin not found; run cargo build --release first" >&2; exit 1; }
version="$("$bin" --version | awk '{print $2}')"
uid=10001

ctx="$(mktemp -d)"
trap 'rm -rf "$ctx"' EXIT
mkdir -p "$ctx/rootfs/usr/local/bin" "$ctx/data/registry" "$ctx/data/run" "$ctx/tmp"
cp "$bin" "$ctx/rootfs/usr/local/bin/gallop"
strip "$ctx/rootfs/usr/local/bin/gallop" 2>/dev/null || true
# Every shared library the binary loads, at the path the dynamic loader looks for it.
ldd "$bin" | awk '/=> \//{print $3} /^\t\//{print $1}' | sort -u | while read -r lib; do
  mkdir -p "$ctx/rootfs$(dirname "$lib")"
  cp -L "$lib" "$ctx/rootfs$lib"
done
cp -r "$root/configs" "$ctx/rootfs/configs"
# The user the containers run as (a name for tools that print one; the id is what counts).
mkdir -p "$ctx/rootfs/etc"
printf 'root:x:0:0::/:/sbin/nologin\ngallop:x:%s:%s::/data:/sbin/nologin\n' "$uid" "$uid" > "$ctx/rootfs/etc/passwd"
printf 'root:x:0:\ngallop:x:%s:\n' "$uid" > "$ctx/rootfs/etc/group"
cat > "$ctx/Dockerfile" <<DOCKERFILE
FROM scratch
# Binary, libraries and configs belong to root (read-only to the process); only the data
# folders (named volumes start as copies of them) and /tmp belong to the user.
COPY rootfs/ /
COPY --chown=$uid:$uid data/ /data/
COPY --chown=$uid:$uid tmp/ /tmp/
USER $uid:$uid
WORKDIR /data
ENV GALLOP_LOG=info
ENTRYPOINT ["/usr/local/bin/gallop"]
CMD ["--help"]
LABEL org.opencontainers.image.title="gallop" org.opencontainers.image.version="$version"
DOCKERFILE
docker build -q -t "gallop:$version" -t gallop:local "$ctx" >"$ctx/build.log" 2>&1 || { cat "$ctx/build.log" >&2; exit 1; }
echo "gallop:$version gallop:local ($(docker image inspect -f '{{.Size}}' gallop:local | awk '{printf "%.1f MB", $1/1e6}'))"
