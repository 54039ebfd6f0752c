# The deployment over TLS (docs/deployment.md, "TLS"): the one way, as router.json5's
# header says. The router's tcp endpoint is REPLACED by tls/0.0.0.0:7447 (no plain
# listener stays) and its certificate is set, as zenohd `--cfg KEY:VALUE` overrides
# applied after router.json5; the service and the sim connect to tls/zenoh:7447 with
# the CA. User/password and access control are unchanged.
#   docker/tls/make-certs.sh docker/tls/out zenoh localhost 127.0.0.1
#   docker-compose -f docker/compose.yaml -f docker/compose.tls.yaml up -d
# Operators then connect to tls/localhost:7447 with the CA (CDS_TLS_DIR: where the
# certificates are, docker/tls/out by default):
#   CDS_ZENOH_CONNECT=tls/localhost:7447 CDS_ZENOH_TLS_ROOT_CA=docker/tls/out/ca.pem \
#     cds send target -0.36 0.10 -0.03 --config docker/config/operator.toml
# router.key stays private (mode 600): the eclipse/zenoh image runs zenohd as root.
services:
  zenoh:
    command: ["-c", "/etc/zenoh/router.json5",
              "--cfg", "listen/endpoints:[\"tls/0.0.0.0:7447\"]",
              "--cfg", "transport/link/tls/root_ca_certificate:\"/etc/zenoh/tls/ca.pem\"",
              "--cfg", "transport/link/tls/listen_certificate:\"/etc/zenoh/tls/router.pem\"",
              "--cfg", "transport/link/tls/listen_private_key:\"/etc/zenoh/tls/router.key\""]
    volumes:
      - type: bind  # never created if missing: run make-certs.sh first
        source: ${CDS_TLS_DIR:-./tls/out}
        target: /etc/zenoh/tls
        read_only: true
  service:
    environment:
      CDS_ZENOH_CONNECT: tls/zenoh:7447
      CDS_ZENOH_TLS_ROOT_CA: /etc/cds/tls/ca.pem
    volumes:
      - type: bind
        source: ${CDS_TLS_DIR:-./tls/out}/ca.pem
        target: /etc/cds/tls/ca.pem
        read_only: true
  sim:
    environment:
      CDS_ZENOH_CONNECT: tls/zenoh:7447
      CDS_ZENOH_TLS_ROOT_CA: /etc/cds/tls/ca.pem
    volumes:
      - type: bind
        source: ${CDS_TLS_DIR:-./tls/out}/ca.pem
        target: /etc/cds/tls/ca.pem
        read_only: true
