# The secured bus (docs/serving.md, "The secured bus"): compose.yaml with TLS on every Zenoh link,
# each process showing its own certificate, and zenohd enforcing the access-control rules of
# `geact certs` (a robot reads and writes only its own keys, a worker serves only its own stages).
#
#   geact certs ./secure --host router --robot sim        # once: CA, per-role certificates, zenohd.json5
#   docker compose -f compose.yaml -f compose.secure.yaml up --build
#
# GEACT_SECURE_DIR points at another profile folder (default ./secure); it is mounted read-only at
# /certs, where zenohd.json5 names its files. A robot on the network connects to tls/HOST:7447 with
# `robot_client simulate --zenoh tcp/HOST:7447 --secure DIR` and its own robot-<id> folder; HOST must
# be one of the router certificate's names (`--host`). tests/test_compose.py parses every command here.

x-secure: &secure
  volumes:
    - ${GEACT_SECURE_DIR:-./secure}:/certs:ro

services:
  router:
    <<: *secure
    command: ["-c", "/certs/zenohd.json5", "--rest-http-port", "8000"]

  gateway:
    <<: *secure
    command: >
      python -m services.cli gateway --mode peer --zenoh-listen "" --connect tls/router:7447 --secure /certs
      --http-host 0.0.0.0 --http-port 8000 --stage-timeout 10

  grounding:
    <<: *secure
    command: >
      python -m services.cli worker grounding --connect tls/router:7447 --secure /certs
      ${GEACT_SOURCE:---checkpoint /ckpt}

  svp:
    <<: *secure
    command: >
      python -m services.cli worker svp --connect tls/router:7447 --secure /certs --device ${GEACT_DEVICE:-cuda:0}
      ${GEACT_SOURCE:---checkpoint /ckpt}

  idm:
    <<: *secure
    command: >
      python -m services.cli worker idm --connect tls/router:7447 --secure /certs --device ${GEACT_DEVICE:-cuda:0}
      ${GEACT_SOURCE:---checkpoint /ckpt}
