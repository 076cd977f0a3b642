# The standard, registry-based build of the Gallop image, for machines that can pull base
# images (this project's own machines cannot: there cluster/image.sh builds the same layout
# FROM scratch out of the local release binary, and this file is not built or tested here).
#
#   docker build -f cluster/Dockerfile -t gallop:local .
#
# Layout, the same as cluster/image.sh makes: /usr/local/bin/gallop (the entrypoint),
# /configs (presets and the URDF), /data/registry and /data/run owned by uid 10001, which
# the container runs as.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
# .cargo/config.toml builds for x86-64-v3 (AVX2 + FMA); set RUSTFLAGS for other CPUs.
RUN cargo build --release --locked --bin gallop \
 && strip target/release/gallop \
 && mkdir -p /out/data/registry /out/data/run /out/tmp /out/secrets

FROM gcr.io/distroless/cc-debian12
COPY --from=build /src/target/release/gallop /usr/local/bin/gallop
COPY --from=build /src/configs /configs
COPY --from=build --chown=10001:10001 /out/data /data
COPY --from=build --chown=10001:10001 /out/secrets /secrets
COPY --from=build --chown=10001:10001 /out/tmp /tmp
USER 10001:10001
WORKDIR /data
ENV GALLOP_LOG=info
ENTRYPOINT ["/usr/local/bin/gallop"]
CMD ["--help"]
