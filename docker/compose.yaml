# docker compose -f docker/compose.yaml up --build
#
# Starts the freepush server and, once its health check passes, a one-shot
# client that runs a closed-loop demo push against it and exits.
# Robots on the network reach the server at <host>:50051; set
# FREEPUSH_BIND=0.0.0.0 to publish beyond this machine (plain-text gRPC: put
# it behind your own network controls).
name: freepush

x-freepush-image: &freepush-image
  image: ${FREEPUSH_IMAGE:-freepush:latest}
  build:
    context: ..
    dockerfile: docker/Dockerfile

services:
  freepush:
    <<: *freepush-image
    restart: unless-stopped
    environment:
      FREEPUSH_LISTEN: 0.0.0.0:50051
      FREEPUSH_METRICS_LISTEN: 0.0.0.0:9090
      FREEPUSH_LOG: ${FREEPUSH_LOG:-info}
      FREEPUSH_LOG_FORMAT: ${FREEPUSH_LOG_FORMAT:-text}
      # Unset: one solver worker per CPU the container may use.
      # FREEPUSH_WORKERS: "2"
      # FREEPUSH_MAX_SESSIONS: "64"
    ports:
      - "${FREEPUSH_BIND:-127.0.0.1}:50051:50051"
      - "${FREEPUSH_BIND:-127.0.0.1}:9090:9090"
    # The image's HEALTHCHECK (freepush health, a grpc.health.v1 check)
    # applies; the demo waits for it.
    stop_signal: SIGTERM
    stop_grace_period: 30s

  demo:
    <<: *freepush-image
    # Same image, the client binary instead of the server.
    entrypoint: ["freepush"]
    command: ["demo", "--server", "http://freepush:50051"]
    healthcheck:
      disable: true
    depends_on:
      freepush:
        condition: service_healthy
    restart: "no"
