# The router stand-in for `make deploy-check` (see router.py): same service name, same config,
# same user as the eclipse/zenoh image (root: it reads router.key of mode 600 as that image does).
ARG BASE=python:3.11-slim
FROM ${BASE}
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONUNBUFFERED=1
RUN python3 -m venv /opt/venv && /opt/venv/bin/python -m pip install --quiet eclipse-zenoh==1.10.2
COPY docker/check/router/router.py /opt/router.py
ENTRYPOINT ["/opt/venv/bin/python", "/opt/router.py"]
CMD ["-c", "/etc/zenoh/router.json5"]
