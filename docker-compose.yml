# Production-like stack: PostgreSQL + Redis, the API, a Celery worker, celery beat and the
# PowerCube controller simulator. Configuration is by PARCAL_* environment variables.
#
# Two secrets are required and have no default (compose refuses to start without them):
#   PARCAL_BOOTSTRAP_TOKEN    the first admin token (e.g. `pcl_$(openssl rand -hex 32)`)
#   PARCAL_POSTGRES_PASSWORD  the database password (URL-safe: `openssl rand -hex 24`)
# Put them in a .env file beside this one (mode 0600) or in the environment; see
# docs/operations.md, "Docker Compose".
name: parcal

# Every parcal service runs the one image built from the Dockerfile here.
x-parcal-image: &parcal-image
  build:
    context: .
    dockerfile: Dockerfile
  image: parcal:${PARCAL_IMAGE_TAG:-latest}

x-parcal-env: &parcal-env
  PARCAL_DATABASE_URL: postgresql+psycopg://parcal:${PARCAL_POSTGRES_PASSWORD:?set PARCAL_POSTGRES_PASSWORD (URL-safe, e.g. openssl rand -hex 24)}@postgres:5432/parcal
  PARCAL_BROKER_URL: redis://redis:6379/0
  PARCAL_RESULT_BACKEND_URL: redis://redis:6379/1
  PARCAL_CONTROLLER_URL: hub:///run/parcal/can.sock
  PARCAL_LOG_FORMAT: json

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: parcal
      POSTGRES_PASSWORD: ${PARCAL_POSTGRES_PASSWORD:?set PARCAL_POSTGRES_PASSWORD (URL-safe, e.g. openssl rand -hex 24)}
      POSTGRES_DB: parcal
    volumes:
      - pgdata:/var/lib/postgresql/data
    networks: [backend]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U parcal -d parcal"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  # No password: Redis is reachable only on the internal backend network (no published
  # port), by the parcal services.
  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redisdata:/data
    networks: [backend]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  api:
    <<: *parcal-image
    command: ["parcal", "serve", "--host", "0.0.0.0", "--port", "8000", "--no-worker"]
    environment:
      <<: *parcal-env
      # only the API reads it (stored as a hash at start); no default: compose refuses
      PARCAL_BOOTSTRAP_TOKEN: ${PARCAL_BOOTSTRAP_TOKEN:?set PARCAL_BOOTSTRAP_TOKEN (the first admin token)}
    # plain HTTP: published on the host's loopback only, for a TLS reverse proxy in front
    ports:
      - "${PARCAL_API_BIND:-127.0.0.1}:${PARCAL_API_PORT:-8000}:8000"
    networks: [backend, frontend]
    depends_on:
      postgres:
        condition: service_healthy
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health/ready', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 10
    restart: unless-stopped

  worker:
    <<: *parcal-image
    command: ["parcal", "worker", "--concurrency", "2"]
    environment:
      <<: *parcal-env
    volumes:
      - canbus:/run/parcal
    networks: [backend]
    depends_on:
      api:
        condition: service_healthy
      controller-sim:
        condition: service_healthy
    # `inspect ping` waits its --timeout for replies, after importing the app (seconds on a
    # busy host): the check's own timeout leaves room for both.
    healthcheck:
      test: ["CMD-SHELL", "celery -A workers.app inspect ping -d celery@$$HOSTNAME --timeout 3"]
      interval: 30s
      timeout: 30s
      retries: 5
      start_period: 30s
    restart: unless-stopped

  beat:
    <<: *parcal-image
    command: ["parcal", "beat"]
    environment:
      <<: *parcal-env
    volumes:
      - beatdata:/data
    networks: [backend]
    depends_on:
      api:
        condition: service_healthy
    restart: unless-stopped

  controller-sim:
    <<: *parcal-image
    # The simulated CAN link is a Unix-socket hub on a volume shared with the worker; the
    # simulator needs no network at all.
    command: ["parcal", "controller-sim", "--socket", "/run/parcal/can.sock", "--bitrate", "1000000", "--errors", "thesis"]
    volumes:
      - canbus:/run/parcal
    network_mode: none
    healthcheck:
      test: ["CMD-SHELL", "test -S /run/parcal/can.sock"]
      interval: 10s
      timeout: 5s
      retries: 10
    restart: unless-stopped

networks:
  # PostgreSQL, Redis and the workers: no route out, nothing published
  backend:
    internal: true
  # the API's published port
  frontend: {}

volumes:
  pgdata:
  redisdata:
  canbus:
  beatdata:
