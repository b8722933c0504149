# sweep on one host with PostgreSQL: one API node, two training workers.
#
#   1. secrets (files in deploy/secrets/, never committed; see its README.md):
#        chmod 0700 deploy/secrets
#        openssl rand -hex 32 > deploy/secrets/postgres_password   # hex: it goes into a URL as is
#        cp server.pem deploy/secrets/server.pem; cp server.key deploy/secrets/server.key
#        chmod 0444 deploy/secrets/*   # bind-mounted as they are: uid 10001 must read them;
#                                      # the 0700 folder keeps other host users out
#   2. docker compose -f deploy/compose.yaml up -d --build
#   3. the first token (the secret is printed once):
#        docker compose -f deploy/compose.yaml run --rm api token create --role admin
#   REST (and the dashboard) on https://HOST:8443, gRPC on HOST:50051, both TLS
#   with tokens; set SWEEP_ALLOWED_HOSTS to the name clients use
#   (SWEEP_ALLOWED_HOSTS=sweep.example.org docker compose … up).
#
# The password is never in this file or in `docker inspect`: PostgreSQL
# reads it with POSTGRES_PASSWORD_FILE, sweep's entrypoint builds SWEEP_DB
# from the same secret. On SIGTERM sweep drains for SWEEP_GRACE_SECONDS (20),
# so stop_grace_period is 30s.

name: sweep

x-sweep-env: &sweep-env
  SWEEP_PG_USER: sweep
  SWEEP_PG_HOSTPORT: postgres:5432
  SWEEP_PG_DATABASE: sweep
  SWEEP_HTTP: 0.0.0.0:8443
  SWEEP_GRPC: 0.0.0.0:50051
  SWEEP_AUTH: required
  SWEEP_TLS_CERT: /run/secrets/server.pem
  SWEEP_TLS_KEY: /run/secrets/server.key
  SWEEP_LOG_FORMAT: json
  SWEEP_GRACE_SECONDS: "20"

x-sweep: &sweep
  build:
    context: ..
    dockerfile: deploy/Containerfile
  image: localhost/sweep:latest
  # SWEEP_DB from the password secret, then sweep with the service's command.
  entrypoint:
    - /bin/sh
    - -c
    - >-
      SWEEP_DB="postgres://$${SWEEP_PG_USER}:$$(cat /run/secrets/postgres_password)@$${SWEEP_PG_HOSTPORT}/$${SWEEP_PG_DATABASE}"
      && export SWEEP_DB && exec /usr/local/bin/sweep "$$@"
    - sweep
  command: ["serve"]
  secrets: [postgres_password, server.pem, server.key]
  depends_on:
    postgres:
      condition: service_healthy
  read_only: true
  tmpfs: [/tmp, /data]
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  stop_signal: SIGTERM
  stop_grace_period: 30s
  restart: unless-stopped

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: sweep
      POSTGRES_DB: sweep
      POSTGRES_PASSWORD_FILE: /run/secrets/postgres_password
    secrets: [postgres_password]
    volumes:
      - pgdata:/var/lib/postgresql/data
    # No published port: only api and worker reach it, on this project's network.
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U sweep -d sweep -h 127.0.0.1"]
      interval: 5s
      timeout: 3s
      retries: 12
      start_period: 10s
    stop_grace_period: 30s
    restart: unless-stopped

  api:
    <<: *sweep
    environment:
      <<: *sweep-env
      SWEEP_ROLE: api
      SWEEP_ALLOWED_HOSTS: ${SWEEP_ALLOWED_HOSTS:-localhost}
    ports:
      - "8443:8443"
      - "50051:50051"
    healthcheck:
      # Inside the container, on its own loopback: -k, and /readyz needs no token.
      test: ["CMD", "curl", "-fsSk", "https://127.0.0.1:8443/readyz"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 20s

  worker:
    <<: *sweep
    environment:
      <<: *sweep-env
      SWEEP_ROLE: worker
      # Training threads; keep equal to the CPU limit below.
      SWEEP_WORKERS: "2"
      # A worker serves only /healthz, /readyz and /metrics: any Host may
      # scrape them (no token needed).
      SWEEP_ALLOWED_HOSTS: "*"
    deploy:
      replicas: 2
      resources:
        limits:
          cpus: "2"
          memory: 4G
    # No published ports: /metrics is reached on the project network.
    healthcheck:
      test: ["CMD", "curl", "-fsSk", "https://127.0.0.1:8443/readyz"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 20s

volumes:
  pgdata: {}

secrets:
  postgres_password:
    file: ./secrets/postgres_password
  server.pem:
    file: ./secrets/server.pem
  server.key:
    file: ./secrets/server.key
