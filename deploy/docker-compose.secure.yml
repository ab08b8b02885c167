# TLS and user/password authentication for docker-compose.yml (docs/deployment.md, section 7).
#
#   deploy/zenoh/make-certs.sh deploy/zenoh/certs router localhost
#   cp deploy/zenoh/users.txt.example deploy/zenoh/users.txt     # then change the passwords,
#                                                                # also in deploy/zenoh/*-secure.json5
#   docker compose -f docker-compose.yml -f deploy/docker-compose.secure.yml up --build
#
# deploy/zenoh (certificates, users file, configurations) is mounted read-only at
# /etc/covrl/zenoh and is every service's working directory, so the relative paths inside the
# configurations resolve. The router then listens on TLS only and admits the users of
# users.txt; the simulators and the trainer connect as users "sim" and "trainer".
# (Paths here are relative to the directory of docker-compose.yml.)

services:
  router:
    command: ["--config", "/etc/covrl/zenoh/router-secure.json5"]
    working_dir: /etc/covrl/zenoh
    volumes:
      - ./deploy/zenoh:/etc/covrl/zenoh:ro

  sim:
    working_dir: /etc/covrl/zenoh
    environment:
      COVRL_CONNECT: tls/router:7447
      COVRL_ZENOH_CONFIG: /etc/covrl/zenoh/sim-secure.json5
    volumes:
      - ./deploy/zenoh:/etc/covrl/zenoh:ro

  trainer:
    working_dir: /etc/covrl/zenoh
    environment:
      COVRL_CONNECT: tls/router:7447
      COVRL_ZENOH_CONFIG: /etc/covrl/zenoh/trainer-secure.json5
    volumes:
      - ./deploy/zenoh:/etc/covrl/zenoh:ro
