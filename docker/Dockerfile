# One image, two commands: `serve` (the CDS control service) and `sim` (the PyBullet client).
#   docker build -f docker/Dockerfile -t cds_service .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 MPLBACKEND=Agg
RUN useradd --create-home --uid 10001 cds
WORKDIR /opt/cds_service
COPY --chown=cds:cds pyproject.toml README.md ./
COPY --chown=cds:cds cds_service ./cds_service
COPY --chown=cds:cds robots ./robots
COPY --chown=cds:cds docker ./docker
RUN docker/install.sh /opt/venv /opt/cds_service && chown -R cds:cds /opt/venv
ENV PATH=/opt/venv/bin:$PATH
USER 10001

# The service's health queryable (cds/<id>/query/health), asked through the router.
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
  CMD ["/opt/cds_service/docker/entrypoint.sh", "health"]
ENTRYPOINT ["/opt/cds_service/docker/entrypoint.sh"]
CMD ["serve"]
