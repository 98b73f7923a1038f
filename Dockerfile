# One image for every parcal process (api, worker, beat, controller-sim).
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
WORKDIR /app
COPY pyproject.toml README.md alembic.ini ./
COPY kinematics kinematics
COPY calibration calibration
COPY service service
COPY workers workers
COPY clients clients
COPY migrations migrations
RUN pip install --no-cache-dir .
RUN useradd --create-home parcal && mkdir -p /data && chown parcal /data
USER parcal
ENV PARCAL_DATA_DIR=/data
EXPOSE 8000
CMD ["parcal", "serve", "--host", "0.0.0.0", "--port", "8000", "--no-worker"]
