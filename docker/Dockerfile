# Multi-stage build of the PhaseShift service: compile in the Rust image, run as a non-root user
# in a slim Debian image with the shipped models baked in and the registry on a volume.
FROM rust:1-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY src src
COPY migrations migrations
RUN cargo build --release --locked --bin phaseshift

FROM debian:bookworm-slim
# CA roots for an https object store (S3 and compatibles).
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates && rm -rf /var/lib/apt/lists/*
RUN useradd --system --uid 10001 --home-dir /srv/phaseshift --create-home phaseshift \
    && mkdir -p /data && chown phaseshift /data
COPY --from=build /src/target/release/phaseshift /usr/local/bin/phaseshift
COPY models /srv/phaseshift/models
WORKDIR /srv/phaseshift
USER phaseshift
VOLUME ["/data"]
EXPOSE 8080 50051
ENV PHASESHIFT_ADDR=0.0.0.0:8080 PHASESHIFT_GRPC_ADDR=0.0.0.0:50051 PHASESHIFT_DATA_DIR=/data PHASESHIFT_MODELS_DIR=/srv/phaseshift/models
ENTRYPOINT ["/usr/local/bin/phaseshift", "serve"]
