# docker compose -f docker/compose.yaml up --build
#
# Starts the freepush server and, once its health check passes, a one-shot
# client that runs a closed-loop demo push against it and exits.
#
# The server speaks TLS and wants a bearer token: make the files first,
# readable by the image's user (uid 10001), with
#   docker/make-certs.sh docker/certs freepush
#   sudo chown 10001 docker/certs/server.key docker/certs/tokens docker/certs/client-token
# (see docker/README.md, "Security"). Robots on the network reach the server
# at https://<host>:50051 with certs/ca.pem and a token from certs/tokens;
# set FREEPUSH_BIND=0.0.0.0 to publish beyond this machine.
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
      FREEPUSH_TLS_CERT: /run/secrets/freepush-server-cert
      FREEPUSH_TLS_KEY: /run/secrets/freepush-server-key
      FREEPUSH_AUTH_TOKEN_FILE: /run/secrets/freepush-tokens
      # Mutual TLS as well: uncomment, and give the health check (below) and
      # every client a certificate signed by the CA (certs/client.pem/.key).
      # FREEPUSH_TLS_CLIENT_CA: /run/secrets/freepush-ca
      # FREEPUSH_CLIENT_TLS_CERT: /run/secrets/freepush-client-cert
      # FREEPUSH_CLIENT_TLS_KEY: /run/secrets/freepush-client-key
      # The image's HEALTHCHECK (freepush health over https) trusts this CA.
      FREEPUSH_CLIENT_TLS_CA: /run/secrets/freepush-ca
      # Unset: one solver worker per CPU the container may use.
      # FREEPUSH_WORKERS: "2"
      # FREEPUSH_MAX_SESSIONS: "64"
    secrets:
      - freepush-server-cert
      - freepush-server-key
      - freepush-ca
      - freepush-tokens
    ports:
      - "${FREEPUSH_BIND:-127.0.0.1}:50051:50051"
      # Prometheus over TLS (same certificate): scrape https://<host>:9090/metrics.
      - "${FREEPUSH_BIND:-127.0.0.1}:9090:9090"
    # The image's HEALTHCHECK (freepush health, a grpc.health.v1 check)
    # applies; the demo waits for it. Token reload: docker compose kill -s HUP freepush
    stop_signal: SIGTERM
    stop_grace_period: 30s

  demo:
    <<: *freepush-image
    # Same image, the client binary instead of the server.
    entrypoint: ["freepush"]
    command: ["demo", "--server", "https://freepush:50051"]
    environment:
      FREEPUSH_CLIENT_TLS_CA: /run/secrets/freepush-ca
      FREEPUSH_CLIENT_TOKEN_FILE: /run/secrets/freepush-client-token
    secrets:
      - freepush-ca
      - freepush-client-token
    healthcheck:
      disable: true
    depends_on:
      freepush:
        condition: service_healthy
    restart: "no"

# Files made by docker/make-certs.sh (FREEPUSH_CERTS: another directory).
secrets:
  freepush-server-cert:
    file: ${FREEPUSH_CERTS:-./certs}/server.pem
  freepush-server-key:
    file: ${FREEPUSH_CERTS:-./certs}/server.key
  freepush-ca:
    file: ${FREEPUSH_CERTS:-./certs}/ca.pem
  freepush-tokens:
    file: ${FREEPUSH_CERTS:-./certs}/tokens
  freepush-client-token:
    file: ${FREEPUSH_CERTS:-./certs}/client-token
  freepush-client-cert:
    file: ${FREEPUSH_CERTS:-./certs}/client.pem
  freepush-client-key:
    file: ${FREEPUSH_CERTS:-./certs}/client.key
