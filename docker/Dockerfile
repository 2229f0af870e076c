# syntax=docker/dockerfile:1
# surgscene CPU image. Build from the repository root:
#   docker build -f docker/Dockerfile -t surgscene:latest .
# The model in weights/ is baked in at /opt/surgscene/weights; mount another native weights
# folder there (or anywhere, and point SURGSCENE_WEIGHTS at it) to serve a different model.
# No API key is baked in: give SURGSCENE_API_KEY or SURGSCENE_API_KEYS_FILE at run time.

# Newer than the crate's MSRV on purpose: the builder is the toolchain the project is tested with.
ARG RUST_VERSION=1.95
ARG DEBIAN_RELEASE=bookworm

FROM rust:${RUST_VERSION}-${DEBIAN_RELEASE} AS builder
WORKDIR /build
# Only what `cargo build` reads: the manifest, the lock file, the sources and proto/ (the
# OpenAPI file is compiled in with include_str!).
COPY Cargo.toml Cargo.lock ./
COPY src ./src
COPY proto ./proto
# Cache mounts keep the registry and the dependency build between image builds; the binary is
# copied out because the target mount is not part of the layer.
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/build/target \
    cargo build --release --locked --bin surgscene \
    && cp target/release/surgscene /usr/local/bin/surgscene

FROM debian:${DEBIAN_RELEASE}-slim AS runtime
# curl only for the HEALTHCHECK: the binary has no probe subcommand.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends curl ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --system --gid 10001 surgscene \
    && useradd --system --uid 10001 --gid surgscene --home-dir /var/lib/surgscene --shell /usr/sbin/nologin surgscene \
    && mkdir -p /var/lib/surgscene \
    && chown surgscene:surgscene /var/lib/surgscene
COPY --from=builder /usr/local/bin/surgscene /usr/local/bin/surgscene
COPY weights/ /opt/surgscene/weights/
# An image without a model would only fail at start-up; say so at build time instead.
# Build with --build-arg ALLOW_NO_WEIGHTS=1 for an image that always gets its weights mounted.
ARG ALLOW_NO_WEIGHTS=0
RUN if [ ! -f /opt/surgscene/weights/config.json ] && [ "$ALLOW_NO_WEIGHTS" != "1" ]; then \
      echo "weights/config.json is missing: train or 'surgscene init --out weights' first, or build with --build-arg ALLOW_NO_WEIGHTS=1 and mount a weights folder" >&2; \
      exit 1; \
    fi

# Listen on every interface inside the container. Binding a non-loopback address makes the
# server refuse to start without an API key, which is what a container should do.
ENV SURGSCENE_ADDR=0.0.0.0:8080 \
    SURGSCENE_WEIGHTS=/opt/surgscene/weights \
    SURGSCENE_LOG_FORMAT=json \
    SURGSCENE_DATA_DIR=/var/lib/surgscene \
    SURGSCENE_RETAIN_DAYS=30
# The session-report store (SQLite, no pixels): a volume so reports outlive the container.
VOLUME ["/var/lib/surgscene"]
WORKDIR /var/lib/surgscene
USER 10001:10001
EXPOSE 8080
# /readyz is open (no key needed) and answers 503 while draining on shutdown.
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
    CMD ["curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:8080/readyz"]
ENTRYPOINT ["/usr/local/bin/surgscene"]
CMD ["serve"]
