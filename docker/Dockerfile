# One image, two commands: `serve` (the CDS control service) and `sim` (the PyBullet client).
#   docker build -f docker/Dockerfile -t cds_service .
# Two stages: the build stage installs the pinned dependencies and the package (a wheel,
# not editable) into /opt/venv and prunes what neither command loads; the runtime stage
# gets only that venv and the entrypoint: no pip, no sources, no headers, no test extras.
# BASE must provide python3 with venv (python:3.11-slim, or the local stand-in that
# `make deploy-check` makes where no registry can be reached).
ARG BASE=python:3.11-slim

FROM ${BASE} AS build
# SWEEP=1 adds Ray and pyarrow (the sweep image: `docker compose --profile sweep`).
ARG SWEEP=0
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 CDS_SWEEP=${SWEEP}
WORKDIR /src
COPY pyproject.toml README.md ./
COPY cds_service ./cds_service
COPY docker/requirements.txt docker/requirements-sweep.txt docker/install.sh docker/prune_venv.py ./docker/
RUN docker/install.sh /opt/venv /src && /opt/venv/bin/python docker/prune_venv.py /opt/venv

FROM ${BASE}
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 MPLBACKEND=Agg PATH=/opt/venv/bin:$PATH
RUN useradd --create-home --uid 10001 cds
COPY --from=build /opt/venv /opt/venv
COPY docker/entrypoint.sh /opt/cds_service/entrypoint.sh
USER 10001
WORKDIR /home/cds

# The service's health queryable (cds/<id>/query/health), asked through the router.
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
  CMD ["/opt/cds_service/entrypoint.sh", "health"]
ENTRYPOINT ["/opt/cds_service/entrypoint.sh"]
CMD ["serve"]
