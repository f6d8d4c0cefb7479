# syntax=docker/dockerfile:1
#
# seeq-serve, CPU image. Build from the repository root (the build context is the workspace root):
#
#   docker build -f docker/Dockerfile -t seeq-serve .
#   docker run --rm -p 50051:50051 -p 9464:9464 seeq-serve
#
# With no checkpoint it serves the built-in DEMO critic (random weights, not SeeQ-3B). For a real critic, mount
# a converted checkpoint directory and point --checkpoint (or SEEQ_CHECKPOINT) at it:
#
#   docker run --rm -p 50051:50051 -p 9464:9464 -v /srv/seeq-3b:/models/seeq:ro \
#     seeq-serve serve --config /etc/seeq/seeq.toml --checkpoint /models/seeq
#
# The CUDA variant is described at the end of this file and in docker/README.md.
# docker/check.sh checks this file without a Docker engine (every COPY source must exist in the repo).

ARG RUST_IMAGE=rust:1.95-slim-bookworm
ARG RUNTIME_IMAGE=debian:bookworm-slim

# ---------------------------------------------------------------------------------------------------------------
# Builder
# ---------------------------------------------------------------------------------------------------------------
FROM ${RUST_IMAGE} AS builder
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
WORKDIR /src

# 1. Dependencies only, cached until Cargo.toml, Cargo.lock, build.rs or the protos change. The crate's own
#    sources are stubbed out; build.rs compiles the protos with protox (pure Rust, no protoc needed). The
#    [[bench]] target must exist for cargo to read the manifest, so it gets a stub too.
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto ./proto
# The workspace's other members (the Rust client, a dependency, and the CPU kernels): small, and built as they are.
COPY clients/rust ./clients/rust
COPY crates ./crates
RUN mkdir -p src benches \
 && echo 'fn main() {}' > src/main.rs \
 && : > src/lib.rs \
 && echo 'fn main() {}' > benches/model.rs \
 && cargo build --release --locked --bin seeq \
 && rm -rf src benches

# 2. The crate itself. COPY keeps the files' modification times from the build context, which can be older
#    than the stub build above, so touch the crate roots to make cargo rebuild the crate; then make sure the
#    binary is the real one, not the stub (the stub prints nothing for --version).
# The files the binary embeds (src/plot.rs's font, src/demo.rs's built-in sim critic).
COPY assets ./assets
COPY src ./src
COPY benches ./benches
RUN touch src/main.rs src/lib.rs \
 && cargo build --release --locked --bin seeq \
 && [[ "$(./target/release/seeq --version)" == "seeq "* ]] \
 && cp target/release/seeq /usr/local/bin/seeq

# ---------------------------------------------------------------------------------------------------------------
# Runtime
# ---------------------------------------------------------------------------------------------------------------
FROM ${RUNTIME_IMAGE} AS runtime

# ca-certificates: the system trust store. The hub download itself (ureq + rustls) carries its own webpki roots;
# the store is for anything else in the image that makes TLS connections, and for operators' debugging.
# Unpinned on purpose: bookworm's security updates replace old package versions, which would break the build.
# hadolint ignore=DL3008
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates \
 && rm -rf /var/lib/apt/lists/*

# Non-root user. HF_HOME is the hub cache (a checkpoint given as owner/name[@revision] is read from it and
# downloaded into it unless HF_HUB_OFFLINE=1): mount a volume there to keep it across containers. A checkpoint
# directory is mounted read-only at /models/seeq. The built-in demo model is written to $TMPDIR (/tmp).
RUN groupadd --system --gid 10001 seeq \
 && useradd --system --uid 10001 --gid seeq --home-dir /var/lib/seeq --create-home --shell /usr/sbin/nologin seeq \
 && mkdir -p /var/cache/huggingface /models/seeq \
 && chown seeq:seeq /var/cache/huggingface
ENV HF_HOME=/var/cache/huggingface \
    RUST_LOG=info

COPY --from=builder /usr/local/bin/seeq /usr/local/bin/seeq
COPY config/seeq.toml /etc/seeq/seeq.toml

# Numeric, so that Kubernetes' runAsNonRoot can verify it.
USER 10001:10001
WORKDIR /var/lib/seeq

# 50051: gRPC (seeq.v1.CriticService, grpc.health.v1, reflection v1). 9464: Prometheus, GET /metrics.
EXPOSE 50051 9464

# No HEALTHCHECK: the server speaks only gRPC and the image carries no probe binary. Orchestrators should use the
# gRPC health protocol (grpc.health.v1.Health/Check) on port 50051 with service "seeq.v1.CriticService" (or "",
# the server as a whole); both answer NOT_SERVING while the model loads and warms up and while draining, SERVING
# in between. The health service needs no bearer token. Kubernetes: a native probe,
#   readinessProbe: { grpc: { port: 50051, service: seeq.v1.CriticService } }
# (native gRPC probes speak plaintext only: with tls_cert/tls_key set, use a probe binary such as grpc_health_probe
# with -tls instead).
#
# On SIGTERM the server stops accepting, drains for up to drain_timeout_s (30 s by default) and exits 0. Give the
# container longer than that before SIGKILL: `docker stop -t 40`, compose stop_grace_period, Kubernetes
# terminationGracePeriodSeconds.
STOPSIGNAL SIGTERM

ENTRYPOINT ["seeq"]
CMD ["serve", "--config", "/etc/seeq/seeq.toml"]

# ---------------------------------------------------------------------------------------------------------------
# CUDA variant (not built here; see docker/README.md)
# ---------------------------------------------------------------------------------------------------------------
# The same two stages, with the CUDA toolkit in the builder and the CUDA runtime libraries in the final image:
#
#   - Builder: FROM nvidia/cuda:12.x-devel-ubuntu22.04 (e.g. 12.4.1-devel-ubuntu22.04, or any 12.x devel
#     tag); install curl, ca-certificates, build-essential and pkg-config with apt; install Rust 1.95 with
#     rustup (`--default-toolchain 1.95.0 --profile minimal`); set CUDA_COMPUTE_CAP to the target GPUs (e.g.
#     ENV CUDA_COMPUTE_CAP=90 for H100, 80 for A100, 89 for L4/L40S), since no GPU is visible at build time;
#     then the same two-step build with the feature on:
#       cargo build --release --locked --features cuda --bin seeq
#   - Runtime: FROM nvidia/cuda:12.x-runtime-ubuntu22.04 of the SAME 12.x version and Ubuntu release as the
#     builder (cuBLAS, cuRAND and NVRTC come from it), then the same user, HF_HOME, config, EXPOSE and
#     ENTRYPOINT as above, with
#       CMD ["serve", "--config", "/etc/seeq/seeq.toml", "--device", "cuda", "--dtype", "bf16"]
#   - Run it with the NVIDIA Container Toolkit, a checkpoint directory mounted at /models/seeq and the hub cache
#     on a volume at HF_HOME:
#       docker run --rm --gpus all -p 50051:50051 -p 9464:9464 \
#         -v /srv/seeq-3b:/models/seeq:ro -v seeq-hf:/var/cache/huggingface \
#         seeq-serve:cuda serve --config /etc/seeq/seeq.toml --device cuda --dtype bf16 --checkpoint /models/seeq
