# GE-Act serving stack on one Docker host (or a swarm): a Zenoh router, the gateway and the
# three workers. Docker has no multicast, so every Zenoh peer connects to the router's explicit
# endpoint (tcp/router:7447); scouting is off in proto/geact_proto/zconfig.py.
#
#   docker compose up --build                 # CPU-only boxes: drop the `deploy` blocks
#   docker compose --profile sim up           # also start the MuJoCo sim client
#
# By default the workers serve the shipped checkpoint (./checkpoints/sim, mounted at /ckpt). Serve
# your own with GEACT_CHECKPOINT_DIR=/path/to/checkpoint, or random weights of a preset with
# GEACT_SOURCE="--preset small". GPU boxes keep the `deploy` blocks and set GEACT_DEVICE=cuda:0;
# CPU-only boxes drop them. Set GEACT_API_TOKEN to require a bearer token. The sim profile runs one
# episode of GEACT_TASK through the gateway and writes out/compose-sim.mp4.
# tests/test_compose.py parses every command here with the real CLIs.

x-geact: &geact
  build: .
  image: geact:latest
  restart: unless-stopped
  environment:
    GEACT_TORCH_THREADS: "${GEACT_TORCH_THREADS:-4}"
  volumes:
    - ${GEACT_CHECKPOINT_DIR:-./checkpoints/sim}:/ckpt:ro
  depends_on:
    router:
      condition: service_healthy

services:
  router:
    image: eclipse/zenoh:1.10.0
    restart: unless-stopped
    command: ["--listen", "tcp/0.0.0.0:7447", "--rest-http-port", "8000", "--no-multicast-scouting"]
    ports:
      - "127.0.0.1:7447:7447"   # loopback only; publish on a LAN address for robots on the network
    healthcheck:
      test: ["CMD-SHELL", "wget -qO- http://127.0.0.1:8000/@/local/router >/dev/null || exit 1"]
      interval: 5s
      timeout: 3s
      retries: 12

  gateway:
    <<: *geact
    command: >
      python -m services.cli gateway --mode peer --zenoh-listen "" --connect tcp/router:7447
      --http-host 0.0.0.0 --http-port 8000 --stage-timeout 10
    environment:
      GEACT_API_TOKEN: "${GEACT_API_TOKEN:-}"
    ports:
      - "127.0.0.1:8000:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2)"]
      interval: 5s
      timeout: 3s
      retries: 24

  grounding:
    <<: *geact
    command: >
      python -m services.cli worker grounding --connect tcp/router:7447 ${GEACT_SOURCE:---checkpoint /ckpt}

  svp:
    <<: *geact
    command: >
      python -m services.cli worker svp --connect tcp/router:7447 --device ${GEACT_DEVICE:-cuda:0}
      ${GEACT_SOURCE:---checkpoint /ckpt}
    deploy:
      replicas: 1
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  idm:
    <<: *geact
    command: >
      python -m services.cli worker idm --connect tcp/router:7447 --device ${GEACT_DEVICE:-cuda:0}
      ${GEACT_SOURCE:---checkpoint /ckpt}
    deploy:
      replicas: 1
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  sim:
    <<: *geact
    profiles: ["sim"]
    restart: "no"
    environment:
      MUJOCO_GL: egl
      GEACT_API_TOKEN: "${GEACT_API_TOKEN:-}"
    volumes:
      - ./out:/out
    command: >
      python -m robot_client simulate --task ${GEACT_TASK:-pick-red-cube-left} --policy remote
      --server http://gateway:8000 --episodes 1 --seed 424242 --video /out/compose-sim.mp4
    depends_on:
      gateway:
        condition: service_healthy
