# Production-like stack: PostgreSQL + Redis, the API, a Celery worker, celery beat and the
# PowerCube controller simulator. Configuration is by PARCAL_* environment variables.
name: parcal

x-parcal-env: &parcal-env
  PARCAL_DATABASE_URL: postgresql+psycopg://parcal:parcal@postgres:5432/parcal
  PARCAL_BROKER_URL: redis://redis:6379/0
  PARCAL_RESULT_BACKEND_URL: redis://redis:6379/1
  PARCAL_CONTROLLER_URL: hub:///run/parcal/can.sock
  PARCAL_BOOTSTRAP_TOKEN: ${PARCAL_BOOTSTRAP_TOKEN:-change-me-bootstrap-admin-token}
  PARCAL_LOG_FORMAT: json

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: parcal
      POSTGRES_PASSWORD: parcal
      POSTGRES_DB: parcal
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U parcal -d parcal"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redisdata:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  api:
    build: .
    image: parcal:latest
    command: ["parcal", "serve", "--host", "0.0.0.0", "--port", "8000", "--no-worker"]
    environment:
      <<: *parcal-env
    ports:
      - "8000:8000"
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
    image: parcal:latest
    command: ["parcal", "worker", "--concurrency", "2"]
    environment:
      <<: *parcal-env
    volumes:
      - canbus:/run/parcal
    depends_on:
      api:
        condition: service_healthy
      controller-sim:
        condition: service_healthy
    healthcheck:
      test: ["CMD-SHELL", "celery -A workers.app inspect ping -d celery@$$HOSTNAME --timeout 5"]
      interval: 30s
      timeout: 10s
      retries: 5
    restart: unless-stopped

  beat:
    image: parcal:latest
    command: ["parcal", "beat"]
    environment:
      <<: *parcal-env
    depends_on:
      api:
        condition: service_healthy
    restart: unless-stopped

  controller-sim:
    image: parcal:latest
    # The simulated CAN link is a Unix-socket hub on a volume shared with the worker.
    command: ["parcal", "controller-sim", "--socket", "/run/parcal/can.sock", "--bitrate", "1000000", "--errors", "thesis"]
    volumes:
      - canbus:/run/parcal
    healthcheck:
      test: ["CMD-SHELL", "test -S /run/parcal/can.sock"]
      interval: 10s
      timeout: 5s
      retries: 10
    restart: unless-stopped

volumes:
  pgdata:
  redisdata:
  canbus:
