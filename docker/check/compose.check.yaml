# `make deploy-check`: the stack of compose.yaml with locally built images; the router is
# the stand-in of docker/check/router (a router-mode zenoh session; no REST plugin).
services:
  zenoh:
    image: cds-zenoh-standin:check
  service:
    image: cds_service:check
  sim:
    image: cds_service:check
