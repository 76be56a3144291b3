# One node on SQLite: docker compose -f docker/compose.sqlite.yaml up --build
services:
  capsubot:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "127.0.0.1:8080:8080"
    environment:
      CAPSUBOT_WORKERS: "2"
      # CAPSUBOT_AUTH_TOKEN: change-me
    volumes:
      - capsubot-data:/data
    stop_grace_period: 40s
volumes:
  capsubot-data:
