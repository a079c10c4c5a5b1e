# The ascore server with the bundled demo scene. Build: docker build -t ascore .
# Run: docker run -p 8080:8080 -v ascore-scenes:/scenes -e ASCORE_ADMIN_TOKEN=... ascore
#
# The build step is the one tests/run.sh (CI) runs: cargo build --release --locked --bin ascore.

FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock rustfmt.toml ./
COPY src src
COPY benches benches
COPY tests tests
RUN cargo build --release --locked --bin ascore

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --home-dir /nonexistent --shell /usr/sbin/nologin ascore \
    && mkdir /scenes && chown ascore /scenes
COPY --from=build /src/target/release/ascore /usr/local/bin/ascore
# The demo scene is copied into the volume's initial content; registered scenes persist in the volume.
COPY --chown=ascore models/ /scenes/
USER ascore
VOLUME /scenes
ENV ASCORE_LISTEN=0.0.0.0:8080 ASCORE_SCENES=/scenes
EXPOSE 8080
HEALTHCHECK --interval=30s --timeout=6s --start-period=20s CMD ["/usr/local/bin/ascore", "health", "--address", "127.0.0.1:8080"]
ENTRYPOINT ["/usr/local/bin/ascore"]
CMD ["serve"]
