# capsubot-server image. Build from the repository root:
#   docker build -f docker/Dockerfile -t capsubot .
#   docker run -p 8080:8080 -v capsubot-data:/data capsubot
# (Written without a Docker engine at hand: untested here.)
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p capsubot-server -p capsubot-client

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --home /data capsubot && mkdir -p /data && chown capsubot /data
COPY --from=build /src/target/release/capsubot-server /usr/local/bin/
COPY --from=build /src/target/release/capsubot /usr/local/bin/
USER capsubot
WORKDIR /data
ENV CAPSUBOT_LISTEN=0.0.0.0:8080 \
    CAPSUBOT_DATABASE=sqlite:///data/capsubot.db \
    RUST_LOG=info
EXPOSE 8080
VOLUME ["/data"]
HEALTHCHECK --interval=30s --timeout=3s CMD ["/bin/sh", "-c", "exec 3<>/dev/tcp/127.0.0.1/8080 && printf 'GET /healthz HTTP/1.0\\r\\n\\r\\n' >&3 && grep -q ok <&3"]
ENTRYPOINT ["/usr/local/bin/capsubot-server"]
