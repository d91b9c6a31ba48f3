# syntax=docker/dockerfile:1
#
# One image for every portalfarm role:
#   docker run ... portalfarm                     serve (coordinator + in-process workers)
#   docker run ... portalfarm coordinator         the coordinator alone
#   docker run ... portalfarm worker              a worker (PORTALFARM_COORDINATOR=http://...)
#   docker run ... portalfarm submit|render|...   any other subcommand
#
# Build from the repository root (the context is cut down by /.dockerignore):
#   docker build -f docker/Dockerfile -t portalfarm:local .
#
# The image listens on 0.0.0.0:8080 (PORTALFARM_ADDR), which portalfarm
# refuses without both tokens: pass PORTALFARM_TOKEN and
# PORTALFARM_WORKER_TOKEN (two different secrets) to serve and coordinator,
# and PORTALFARM_WORKER_TOKEN to workers.

ARG RUST_VERSION=1.95
ARG DEBIAN_RELEASE=bookworm

FROM rust:${RUST_VERSION}-slim-${DEBIAN_RELEASE} AS builder
WORKDIR /src

# Dependencies first, in a layer of their own that only a change of
# Cargo.toml or Cargo.lock rebuilds: the real manifest over stub sources.
# Bench, test and example targets are dropped from the manifest (their files
# are not in the build context); they do not change the dependency graph.
COPY Cargo.toml Cargo.lock ./
RUN awk '/^\[\[(bench|test|example)\]\]/ { skip = 1; next } /^\[/ { skip = 0 } !skip' \
        Cargo.toml > Cargo.toml.bin \
    && mv Cargo.toml.bin Cargo.toml \
    && mkdir -p src \
    && echo 'fn main() {}' > src/main.rs \
    && touch src/lib.rs \
    && cargo build --release --locked --bin portalfarm \
    && rm -rf src target/release/.fingerprint/portalfarm-* target/release/portalfarm*

# The crate itself (it embeds scenes/ at compile time; build.rs fingerprints
# the sources that decide a sample, see src/render/version.rs).
COPY build.rs ./
COPY src ./src
COPY scenes ./scenes
COPY api ./api
RUN cargo build --release --locked --bin portalfarm \
    && install -D -m 0755 target/release/portalfarm /out/usr/local/bin/portalfarm

# The health probe, the bundled scenes and the licence files.
COPY docker/healthcheck.sh ./docker/
# Cargo.toml always exists; the LICENSE*/COPYING*/NOTICE* patterns may match nothing.
COPY Cargo.toml Cargo.lock LICENSE* COPYING* NOTICE* ./legal/
RUN install -D -m 0755 docker/healthcheck.sh /out/usr/local/bin/portalfarm-healthcheck \
    && mkdir -p /out/usr/share/portalfarm /out/usr/share/doc/portalfarm \
    && cp -r scenes /out/usr/share/portalfarm/scenes \
    && rm -rf /out/usr/share/portalfarm/scenes/renders \
    && for f in legal/LICENSE* legal/COPYING* legal/NOTICE*; do \
           if [ -f "$f" ]; then cp "$f" /out/usr/share/doc/portalfarm/; fi; \
       done \
    && cp legal/Cargo.lock /out/usr/share/doc/portalfarm/Cargo.lock \
    && licence=$(sed -n 's/^license = "\(.*\)"$/\1/p' legal/Cargo.toml) \
    && { \
           echo "portalfarm is licensed under ${licence:-the terms in its Cargo.toml}."; \
           echo "Licence texts shipped with the source are in this folder (LICENSE*, if any)."; \
           echo "The binary statically links the Rust crates listed, with their exact"; \
           echo "versions, in Cargo.lock beside this file (each under its own licence, as"; \
           echo "published on crates.io) and SQLite, which is in the public domain."; \
       } > /out/usr/share/doc/portalfarm/copyright

FROM debian:${DEBIAN_RELEASE}-slim AS runtime

LABEL org.opencontainers.image.title="portalfarm" \
      org.opencontainers.image.description="Ray tracer for scenes with viewing portals, served as a distributed tile-render farm" \
      org.opencontainers.image.licenses="MIT OR Apache-2.0"

# CA certificates only; Debian's security updates replace older package
# versions, so pinning them would break rebuilds.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/*

# A fixed numeric user, so Kubernetes' runAsNonRoot can check it; /data is
# the coordinator's database folder.
RUN groupadd --system --gid 10001 portalfarm \
    && useradd --system --uid 10001 --gid portalfarm --home-dir /data \
        --no-create-home --shell /usr/sbin/nologin portalfarm \
    && install -d -o 10001 -g 10001 -m 0750 /data

COPY --from=builder /out/ /

ENV PORTALFARM_ADDR=0.0.0.0:8080 \
    PORTALFARM_DATA=/data

# `portalfarm submit scenes/hallway.obj ...` works from here.
WORKDIR /usr/share/portalfarm
USER 10001:10001
VOLUME ["/data"]
EXPOSE 8080

# serve/coordinator: GET /healthz on PORTALFARM_ADDR (or --addr); a worker:
# GET /healthz of its coordinator. See docker/healthcheck.sh.
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD ["portalfarm-healthcheck"]

ENTRYPOINT ["portalfarm"]
CMD ["serve"]
