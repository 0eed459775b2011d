# syntax=docker/dockerfile:1
#
# freepush container image: the gRPC MPC server (`freepush-server`) and the
# command-line client (`freepush`, used by the HEALTHCHECK and the demo).
#
# Default (full multi-stage build, needs a registry for the base images):
#
#     docker build -f docker/Dockerfile -t freepush .
#
# Packaging binaries you built yourself on Debian bookworm (x86_64 or the
# image's architecture), without a Rust image: put `freepush-server` and
# `freepush` alone in a directory and use that directory as the context:
#
#     docker build -f docker/Dockerfile --target runtime-prebuilt -t freepush DIR
#
# docker/verify.sh uses the second form with podman to test this file on a
# machine that can pull no image.
#
# Stage order matters for podman/buildah: with --target runtime-prebuilt the
# stages after it (the Rust build) are never looked at, so no Rust image is
# needed; BuildKit and buildah both skip the stages the target does not use.

ARG RUNTIME_IMAGE=debian:bookworm-slim
# Any Rust image based on Debian bookworm, so that the binaries link against
# the same glibc and libipopt as the runtime stage. The workspace's locked
# dependencies need Rust >= 1.89 (nalgebra 0.35, num-dual 0.15).
ARG RUST_IMAGE=rust:1.95-bookworm

# ---------------------------------------------------------------------------
# runtime-base: Debian slim + the Ipopt runtime + non-root user + the image's
# configuration. Both final stages below inherit everything from here.
# ---------------------------------------------------------------------------
FROM ${RUNTIME_IMAGE} AS runtime-base

# coinor-libipopt1v5 pulls in MUMPS, BLAS/LAPACK, libgfortran and libstdc++:
# that is everything `ldd freepush-server` asks for beyond glibc.
RUN set -eux; \
    apt-get update; \
    apt-get install -y --no-install-recommends coinor-libipopt1v5; \
    rm -rf /var/lib/apt/lists/* /var/cache/apt/archives/*.deb; \
    groupadd --system --gid 10001 freepush; \
    useradd --system --uid 10001 --gid 10001 --home-dir /home/freepush \
        --create-home --shell /usr/sbin/nologin freepush

# Every flag of `freepush-server serve` has an environment variable (see
# `freepush-server serve --help`); the entrypoint passes no flags, so the
# container is configured entirely through these:
#   FREEPUSH_LISTEN          gRPC address (keep the port in step with the
#                            HEALTHCHECK, which reads its port from here)
#   FREEPUSH_METRICS_LISTEN  Prometheus /metrics address; set it empty to
#                            turn metrics off
#   FREEPUSH_WORKERS         solver worker processes (unset: one per CPU the
#                            container may use)
#   FREEPUSH_MAX_SESSIONS    cap on concurrent robot streams (unset: 64)
#   FREEPUSH_DRAIN_TIMEOUT_S how long streams may go on after SIGTERM (10)
#   FREEPUSH_LOG             log level or filter (info, debug, ...)
#   FREEPUSH_LOG_FORMAT      text | json
#   FREEPUSH_TLS_CERT, FREEPUSH_TLS_KEY, FREEPUSH_TLS_CLIENT_CA
#                            TLS (and client certificates) from mounted files
#   FREEPUSH_AUTH_TOKEN_FILE bearer tokens, one per line (SIGHUP reloads)
#   FREEPUSH_INSECURE        true: serve 0.0.0.0 without authentication
# On 0.0.0.0 the server refuses to start without tokens, client
# certificates or FREEPUSH_INSECURE=true (see docker/README.md, "Security").
# (`freepush-server serve --help` lists the rest, each with its variable.)
ENV FREEPUSH_LISTEN=0.0.0.0:50051 \
    FREEPUSH_METRICS_LISTEN=0.0.0.0:9090 \
    FREEPUSH_LOG=info \
    FREEPUSH_LOG_FORMAT=text

# 50051: gRPC (freepush.v1, grpc.health.v1, reflection); 9090: Prometheus.
EXPOSE 50051/tcp 9090/tcp

USER 10001:10001
WORKDIR /home/freepush

# A grpc.health.v1 check made by our own client (health needs no token).
# Shell form on purpose: the port follows FREEPUSH_LISTEN (everything after
# its last ':'), and the scheme is https when the server has a certificate;
# the client then trusts FREEPUSH_CLIENT_TLS_CA (and shows
# FREEPUSH_CLIENT_TLS_CERT/KEY to a server that asks for client certificates).
HEALTHCHECK --interval=15s --timeout=5s --start-period=20s --retries=3 \
    CMD freepush health --server "$([ -n "$FREEPUSH_TLS_CERT" ] && echo https || echo http)://127.0.0.1:${FREEPUSH_LISTEN##*:}" || exit 1

# The server handles SIGTERM/SIGINT itself (graceful shutdown), so it runs
# directly as PID 1 with no shell in between.
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/freepush-server"]
CMD ["serve"]

LABEL org.opencontainers.image.title="freepush" \
      org.opencontainers.image.description="gRPC nonlinear MPC (Ipopt) for robots pushing boxes" \
      org.opencontainers.image.licenses="MIT OR Apache-2.0"

# ---------------------------------------------------------------------------
# runtime-prebuilt: the same image from binaries built outside (context = a
# directory holding exactly `freepush-server` and `freepush`).
# ---------------------------------------------------------------------------
FROM runtime-base AS runtime-prebuilt
COPY --chmod=0755 freepush-server freepush /usr/local/bin/

# ---------------------------------------------------------------------------
# build: compile both binaries from the repository (context = repo root).
# ---------------------------------------------------------------------------
FROM ${RUST_IMAGE} AS build

RUN set -eux; \
    apt-get update; \
    apt-get install -y --no-install-recommends \
        coinor-libipopt-dev g++ cmake pkg-config libclang-dev protobuf-compiler; \
    rm -rf /var/lib/apt/lists/*

WORKDIR /src
# .dockerignore keeps target/ (and other local state) out of this copy. The
# repository's .cargo/config.toml comes along: its IPOPT_NO_PKG_CONFIG=1 makes
# ipopt-sys link Debian's shared libipopt.so, which the runtime stage has.
COPY . .

RUN --mount=type=cache,target=/usr/local/cargo/registry,sharing=locked \
    --mount=type=cache,target=/src/target,sharing=locked \
    set -eux; \
    cargo build --release --locked -p freepush-server -p freepush-client; \
    install -D -m 0755 target/release/freepush-server /out/freepush-server; \
    install -D -m 0755 target/release/freepush /out/freepush

# ---------------------------------------------------------------------------
# runtime (default target): runtime-base + the binaries from the build stage.
# ---------------------------------------------------------------------------
FROM runtime-base AS runtime
COPY --from=build /out/freepush-server /out/freepush /usr/local/bin/
