# The service on containers: the eclipse/zenoh router, the api (connected to it, no embedded router),
# and scalable sim and agent workers running the same commands as on bare machines.
#   docker compose up --scale sim-worker=4 --scale agent-worker=2
# tests/test_compose.py checks that every command below parses with the feudalnav CLI.
x-feudalnav: &feudalnav
  image: ${FEUDALNAV_IMAGE:-feudalnav:latest}  # the project installed (pip install .) in a Python 3.11 image
  restart: unless-stopped
  environment:
    FEUDALNAV_DATA_DIR: /data
    FEUDALNAV_LOG_LEVEL: INFO
  volumes:
    - feudalnav-data:/data
  depends_on:
    - router

services:
  router:
    image: eclipse/zenoh:1.10.2  # same release as the eclipse-zenoh pin in pyproject.toml
    restart: unless-stopped
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "7447:7447"

  api:
    <<: *feudalnav
    command: ["feudalnav", "api", "--connect", "tcp/router:7447", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
    ports:
      - "8000:8000"

  sim-worker:
    <<: *feudalnav
    command: ["feudalnav", "sim-worker", "--connect", "tcp/router:7447", "--data-dir", "/data", "--concurrency", "2", "--max-concurrency", "8"]
    deploy:
      replicas: 1

  agent-worker:
    <<: *feudalnav
    command: ["feudalnav", "agent-worker", "--connect", "tcp/router:7447"]
    deploy:
      replicas: 1

volumes:
  feudalnav-data:
