# One image for the server, the migration job and the workers (docker-compose.yml picks the command:
# `fabloop serve`, `fabloop db upgrade`, `fabloop worker`, `fabloop token create ...`).
#
# Stage 1 builds wheels (pybullet may have to compile from source on some platforms, which needs a C++
# toolchain); stage 2 installs them into a slim image without the toolchain and runs as a non-root user.

FROM python:3.11-slim AS build
RUN apt-get update && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY pyproject.toml README.md alembic.ini ./
COPY optimizer ./optimizer
COPY sim ./sim
COPY service ./service
COPY workers ./workers
COPY fabloop ./fabloop
COPY migrations ./migrations
RUN pip wheel --no-cache-dir --wheel-dir /wheels .

FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    OPENBLAS_NUM_THREADS=1 \
    OMP_NUM_THREADS=1 \
    MKL_NUM_THREADS=1
COPY --from=build /wheels /wheels
RUN pip install --no-cache-dir /wheels/*.whl && rm -rf /wheels
RUN useradd --create-home --uid 1000 fabloop
USER fabloop
WORKDIR /home/fabloop
EXPOSE 8000
# docker stop sends SIGTERM: the server drains, a worker posts its current trial and releases its robot.
STOPSIGNAL SIGTERM
ENTRYPOINT ["fabloop"]
CMD ["--help"]
