# One image for every parcal process (api, worker, beat, controller-sim).
#
# Everything installed comes from a lock file with hashes: uv itself from tools/uv.lock
# (pip --require-hashes), the runtime dependencies from uv.lock (uv sync --locked), the
# build backend of parcal's own wheel from tools/build.lock. Pin the base image by digest
# where the registry is reachable: --build-arg PYTHON_IMAGE=python:3.11-slim-bookworm@sha256:...
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# ---------------------------------------------------------------- build stage
FROM ${PYTHON_IMAGE} AS build
ENV PYTHONDONTWRITEBYTECODE=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    UV_PROJECT_ENVIRONMENT=/opt/parcal \
    UV_PYTHON=/usr/local/bin/python3 \
    UV_PYTHON_DOWNLOADS=never \
    UV_COMPILE_BYTECODE=1 \
    UV_LINK_MODE=copy \
    UV_NO_PROGRESS=1 \
    UV_NO_CACHE=1
WORKDIR /src
# uv, hash-pinned (the same uv the Makefile uses)
COPY tools/uv.lock tools/build.lock tools/
RUN python -m venv /opt/uv \
    && /opt/uv/bin/pip install --no-cache-dir --require-hashes --no-deps -r tools/uv.lock
# The runtime dependencies exactly as locked (no dev extra), before the sources so that
# this layer is reused while only the code changes.
COPY pyproject.toml uv.lock ./
RUN /opt/uv/bin/uv sync --locked --no-dev --no-editable --no-install-project
# parcal itself, as a wheel (not editable) built with the locked build backend
COPY README.md alembic.ini ./
COPY kinematics kinematics
COPY calibration calibration
COPY devices devices
COPY service service
COPY workers workers
COPY clients clients
COPY migrations migrations
RUN /opt/uv/bin/uv build --wheel --build-constraints tools/build.lock --require-hashes \
        -o /tmp/dist \
    && /opt/uv/bin/uv pip install --python /opt/parcal/bin/python --no-deps /tmp/dist/parcal-*.whl \
    && /opt/parcal/bin/parcal --help > /dev/null

# -------------------------------------------------------------- runtime stage
FROM ${PYTHON_IMAGE}
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/parcal/bin:$PATH \
    PARCAL_DATA_DIR=/data
COPY --from=build /opt/parcal /opt/parcal
# The parcal user owns /data (SQLite, beat schedule, admin token) and /run/parcal (the
# CAN hub's socket). They are made here, before USER: Docker copies an image directory's
# ownership into a fresh named volume mounted on it, so the volumes are writable too.
RUN groupadd --system --gid 10001 parcal \
    && useradd --system --uid 10001 --gid parcal --create-home --home-dir /home/parcal parcal \
    && install -d -o parcal -g parcal -m 0750 /data /run/parcal
USER parcal
WORKDIR /home/parcal
EXPOSE 8000
CMD ["parcal", "serve", "--host", "0.0.0.0", "--port", "8000", "--no-worker"]
