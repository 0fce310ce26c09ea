# Two semmap replicas on one PostgreSQL database behind Caddy (TLS, websocket upgrade).
#   docker compose -f deploy/compose.yaml up --build
# Robots and browsers use https://localhost (Caddy's own local CA; use a real domain for a public certificate).
# A replica that does not own a robot's map sends it to the owner's SEMMAP_ADVERTISE_URL, so each replica
# advertises an address the robots can reach: here each replica is also published on its own port.
name: semmap

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: semmap
      POSTGRES_PASSWORD: semmap
      POSTGRES_DB: semmap
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U semmap"]
      interval: 2s
      retries: 30

  semmap-1: &replica
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    environment: &env
      SEMMAP_DATABASE_URL: postgresql+psycopg://semmap:semmap@postgres/semmap
      SEMMAP_HOST: 0.0.0.0
      SEMMAP_PORT: "8000"
      SEMMAP_ADVERTISE_URL: http://localhost:8001
      SEMMAP_LEASE_S: "10"
      SEMMAP_VIEWER: "0"
    ports: ["8001:8000"]
    depends_on:
      postgres: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/v1/ready')"]
      interval: 5s
      retries: 12

  semmap-2:
    <<: *replica
    environment:
      <<: *env
      SEMMAP_ADVERTISE_URL: http://localhost:8002
    ports: ["8002:8000"]

  proxy:
    image: caddy:2
    ports: ["443:443"]
    volumes:
      - ./Caddyfile:/etc/caddy/Caddyfile:ro
    depends_on: [semmap-1, semmap-2]

volumes:
  pgdata:
