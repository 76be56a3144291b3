# syntax=docker/dockerfile:1
# capsubot-server image (and the capsubot CLI beside it). Build from the repository root with
# BuildKit (the default builder of Docker 23+):
#   docker build -f docker/Dockerfile -t capsubot .
#   docker run -p 8080:8080 -v capsubot-data:/data capsubot
# The cargo registry and the target directory are BuildKit cache mounts: a change to the
# sources recompiles the workspace's own crates only, never the dependencies.
# Checked without a Docker engine by server/tests/api/deploy.rs (hadolint when installed, the
# HEALTHCHECK command run against a real server as the image runs it, the settings it names).
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry,sharing=locked \
    --mount=type=cache,target=/src/target,sharing=locked \
    cargo build --release --locked -p capsubot-server -p capsubot-client \
    && mkdir -p /out \
    && cp target/release/capsubot-server target/release/capsubot /out/

FROM debian:bookworm-slim
# CA roots for the CLI's https:// servers; a system user 10001 owning the data volume.
# ca-certificates unpinned on purpose: the newest roots of the base image's release.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home-dir /data capsubot \
    && mkdir -p /data && chown 10001:10001 /data
COPY --from=build /out/capsubot-server /out/capsubot /usr/local/bin/
USER 10001:10001
WORKDIR /data
ENV CAPSUBOT_LISTEN=0.0.0.0:8080 \
    CAPSUBOT_DATABASE=sqlite:///data/capsubot.db \
    RUST_LOG=info
EXPOSE 8080
VOLUME ["/data"]
# The probe asks CAPSUBOT_LISTEN's port for /healthz: no shell, no curl.
HEALTHCHECK --interval=30s --timeout=5s --start-period=10s --retries=3 \
    CMD ["/usr/local/bin/capsubot-server", "healthcheck", "--timeout-seconds", "3"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/capsubot-server"]
