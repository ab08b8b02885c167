# TLS and user/password authentication for docker-compose.yml (docs/deployment.md, section 7).
#
#   deploy/zenoh/make-certs.sh deploy/zenoh/certs router localhost
#   cp deploy/zenoh/users.txt.example deploy/zenoh/users.txt     # then change the passwords,
#                                                                # also in deploy/zenoh/*-secure.json5
#   docker compose -f docker-compose.yml -f deploy/docker-compose.secure.yml up --build
#
# deploy/zenoh (certificates, users file, configurations) is mounted read-only at
# /etc/covrl/zenoh and is every service's working directory, so the relative paths inside the
# configurations resolve. The router then listens on TLS only, admits the users of users.txt
# and applies its access control: the simulators connect as user "sim" (they may serve), the
# trainer as "trainer" (it may send requests, not serve).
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
    healthcheck:
      # The router's access control lets user "sim" serve, not list simulators: the health
      # check lists them as a client would, with the trainer's configuration.
      test:
        - CMD-SHELL
        - >-
          covrl sim list --zenoh-config /etc/covrl/zenoh/trainer-secure.json5
          | grep -q "^sim-$$(hostname) "

  trainer:
    working_dir: /etc/covrl/zenoh
    environment:
      COVRL_CONNECT: tls/router:7447
      COVRL_ZENOH_CONFIG: /etc/covrl/zenoh/trainer-secure.json5
    volumes:
      - ./deploy/zenoh:/etc/covrl/zenoh:ro
