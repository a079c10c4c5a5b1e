# The ascore server with the bundled demo scenes.
#
#   docker build -t ascore .
#   docker run -p 8080:8080 -p 50051:50051 -v ascore-scenes:/scenes -e ASCORE_ADMIN_TOKEN=... ascore
#
# The last stage (`runtime`) builds the binary in the `build` stage, with the build step tests/run.sh (CI) runs.
# To package a binary built outside Docker instead (cargo build --release --locked --bin ascore, on a glibc no
# newer than bookworm's 2.36), build the `prebuilt` stage: it copies target/release/ascore from the context (strip
# it first, `objcopy --strip-debug target/release/ascore`: the line tables make it 237 MB instead of 49 MB).
#
#   docker build --target prebuilt -t ascore .
#
# Both stages share `runtime-base`, so the two images differ in the binary's origin only. tests/container_check.py
# builds `prebuilt` with buildah and runs it, and fails when the build stage's COPY lines miss a file the release
# build reads (cargo's dep-info), so keep every input of `cargo build` in them.

FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto proto
COPY src src
COPY models models
COPY benches benches
RUN cargo build --release --locked --bin ascore && objcopy --strip-debug target/release/ascore

FROM debian:bookworm-slim AS runtime-base
RUN useradd --system --uid 10001 --home-dir /nonexistent --shell /usr/sbin/nologin ascore \
    && mkdir /scenes && chown ascore /scenes
# The demo scenes are the volume's initial content; registered scenes persist in the volume.
COPY --chown=ascore models/ /scenes/
USER ascore
VOLUME /scenes
# docker stop sends SIGTERM, then SIGKILL after 10 s: the server stops accepting, gives requests in flight 8 s
# (drain_timeout_ms) and exits 0 inside that grace period.
ENV ASCORE_LISTEN=0.0.0.0:8080 ASCORE_GRPC_LISTEN=0.0.0.0:50051 ASCORE_SCENES=/scenes ASCORE_DRAIN_TIMEOUT_MS=8000
EXPOSE 8080 50051
HEALTHCHECK --interval=30s --timeout=6s --start-period=20s CMD ["/usr/local/bin/ascore", "health", "--address", "127.0.0.1:8080"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/ascore"]
CMD ["serve"]

FROM runtime-base AS prebuilt
COPY target/release/ascore /usr/local/bin/ascore

FROM runtime-base AS runtime
COPY --from=build /src/target/release/ascore /usr/local/bin/ascore
