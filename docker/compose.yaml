# The deployment: a Zenoh router with authentication and access control, the CDS
# service and the PyBullet client, both in client mode through the router.
#   docker compose -f docker/compose.yaml up
# Over TLS: add `-f docker/compose.tls.yaml` (docs/deployment.md, "TLS").
# Ports: 7447/tcp is the Zenoh protocol (operators connect here with their
# credentials, e.g. `cds send target ... --config docker/config/operator.toml`), the
# only one published: the router loads no REST plugin (an HTTP entry point without
# the router's authentication), so nothing would listen on 8000.
services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    ports:
      - "7447:7447"
    volumes:
      - ./config/router.json5:/etc/zenoh/router.json5:ro
      - ./config/credentials.txt:/etc/zenoh/credentials.txt:ro
  service:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: ["serve"]
    environment:
      CDS_CONFIG: /etc/cds/cds.toml
    volumes:
      - ./config/service.toml:/etc/cds/cds.toml:ro
      - ./config/service-zenoh.json5:/etc/cds/zenoh.json5:ro
      # Long syntax: without out/demo/grasp_set.json (made by `make demo`; or the file
      # CDS_MODEL names) the stack refuses to start, instead of creating an empty
      # directory of that name as the short syntax would. (The compose spec's
      # `bind: {create_host_path: false}` says the same, but docker-compose 1.29
      # rejects the key; the long syntax never creates the path in either.)
      - type: bind
        source: ${CDS_MODEL:-../out/demo/grasp_set.json}
        target: /etc/cds/grasp_set.json
        read_only: true
    restart: unless-stopped  # e.g. when it starts before the router listens
    depends_on:
      - zenoh
  sim:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: ["sim", "--realtime"]
    environment:
      CDS_CONFIG: /etc/cds/cds.toml
    volumes:
      - ./config/sim.toml:/etc/cds/cds.toml:ro
      - ./config/sim-zenoh.json5:/etc/cds/zenoh.json5:ro
    restart: unless-stopped
    depends_on:
      - service

  # --- Sweeps on a Ray cluster (profile "sweep"; docs/sweeps.md) -------------------
  # A head and N workers from the project's image built with SWEEP=1, token
  # authentication on every node (RAY_AUTH_TOKEN, e.g. from `ray get-auth-token --generate`):
  #   RAY_AUTH_TOKEN=... docker compose -f docker/compose.yaml --profile sweep up -d --scale ray-worker=3 ray-head ray-worker
  #   RAY_AUTH_TOKEN=... docker compose -f docker/compose.yaml --profile sweep run --rm sweep sweep sweeps/paper.toml --resume
  ray-head:
    profiles: ["sweep"]
    image: cds_service:sweep
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        SWEEP: "1"
    command: ["ray", "start", "--head", "--port", "6379", "--num-cpus", "${RAY_HEAD_CPUS:-1}",
              "--include-dashboard=false", "--disable-usage-stats", "--block"]
    environment: &ray-env
      RAY_AUTH_MODE: token
      RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:-}  # the same token on every node; Ray refuses to start without one
    shm_size: 2gb
    healthcheck: &ray-health  # the cluster answers (the image's own check asks for the CDS service)
      test: ["CMD", "ray", "status", "--address", "ray-head:6379"]
      interval: 10s
      timeout: 8s
      start_period: 20s
  ray-worker:
    profiles: ["sweep"]
    image: cds_service:sweep
    command: ["ray", "start", "--address", "ray-head:6379", "--num-cpus", "${RAY_WORKER_CPUS:-1}",
              "--disable-usage-stats", "--block"]
    environment: *ray-env
    shm_size: 2gb
    healthcheck: *ray-health
    depends_on:
      - ray-head
  # The driver: runs a spec on the cluster; the specs, the grasp set and the results are
  # the host's sweeps/ and out/ folders (the workers get the grasp set as data).
  sweep:
    profiles: ["sweep"]
    image: cds_service:sweep
    command: ["sweep", "sweeps/paper.toml", "--resume"]
    working_dir: /work
    healthcheck:
      disable: true  # a run that ends, not a service
    environment:
      <<: *ray-env
      RAY_ADDRESS: ray-head:6379
    volumes:
      - ../sweeps:/work/sweeps:ro
      - ../out:/work/out
    depends_on:
      - ray-head
