# Scale-out: PostgreSQL and three replicas on one queue: one `api` replica (APIs and the
# dashboard, no jobs) and two `worker` replicas (jobs only).
#   docker compose -f docker/compose.yaml up --build
#   docker compose -f docker/compose.yaml up --scale worker=4   # more workers
# (Written without a Docker engine at hand: the flags and variables it uses are checked by
# the test server/tests/api/deploy.rs.)
x-capsubot: &capsubot
  build:
    context: ..
    dockerfile: docker/Dockerfile
  depends_on:
    postgres:
      condition: service_healthy
  restart: unless-stopped
  stop_grace_period: 40s
  ulimits:
    nofile: {soft: 65536, hard: 65536}

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: capsubot
      POSTGRES_PASSWORD: capsubot
      POSTGRES_DB: capsubot
    volumes:
      - capsubot-pg:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U capsubot -d capsubot"]
      interval: 5s
      timeout: 3s
      retries: 10

  api:
    <<: *capsubot
    ports:
      - "127.0.0.1:8080:8080"
    environment:
      CAPSUBOT_DATABASE: postgres://capsubot:capsubot@postgres:5432/capsubot
      CAPSUBOT_ROLE: api
      CAPSUBOT_DATABASE_CONNECTIONS: "20"
      # CAPSUBOT_AUTH_TOKEN: change-me

  worker:
    <<: *capsubot
    deploy:
      replicas: 2
    environment:
      CAPSUBOT_DATABASE: postgres://capsubot:capsubot@postgres:5432/capsubot
      CAPSUBOT_ROLE: worker
      CAPSUBOT_WORKERS: "2"
      CAPSUBOT_DATABASE_CONNECTIONS: "10"

volumes:
  capsubot-pg:
