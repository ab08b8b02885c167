# covrl with Docker Compose: a Zenoh router, simulators and a trainer, connected over TCP
# (multicast scouting does not cross Docker networks). See docs/deployment.md.
#
#   docker compose up --build                 # train with the defaults below
#   docker compose up --build --scale sim=4   # four simulators
#   COVRL_STEPS=2000000 COVRL_N_ENVS=16 docker compose up
#   docker compose up --abort-on-container-exit --exit-code-from trainer   # stop all when training ends
#
# Every setting is an environment variable (from the shell or a .env file beside this file),
# with the default shown after ":-". Runs and checkpoints go to the "runs" volume (/runs).
# TLS and authentication: add -f deploy/docker-compose.secure.yml (see that file).

x-covrl: &covrl
  image: covrl:${COVRL_TAG:-latest}
  build: .
  init: true  # forwards SIGTERM to covrl, so `docker compose stop` shuts down cleanly

services:
  router:
    # The official Zenoh router, the same version as the eclipse-zenoh Python binding.
    # (covrl's own image can stand in: image covrl, command covrl router.)
    image: eclipse/zenoh:1.10.2
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    init: true
    restart: unless-stopped
    ports:
      # Published so that simulators and trainers on other hosts can join with
      # --connect tcp/THIS-HOST:7447; set COVRL_ROUTER_BIND=127.0.0.1 to keep it local.
      - "${COVRL_ROUTER_BIND:-0.0.0.0}:${COVRL_ROUTER_PORT:-7447}:7447"
    # The router image holds no tools to probe it; the simulators' health check goes through
    # it (a simulator is healthy only once the router lists it), so the trainer waits for both.

  sim:
    <<: *covrl
    # Zenoh client mode (deploy/zenoh/client.json5), like the trainer: all traffic through the
    # router, no listener. The id is the container's host name: unique per replica with --scale.
    command:
      - sh
      - -c
      - >-
        exec covrl sim serve --zenoh-config "$$COVRL_ZENOH_CONFIG" --connect "$$COVRL_CONNECT"
        --id "sim-$$(hostname)" --max-sessions "$$COVRL_MAX_SESSIONS" --max-envs "$$COVRL_MAX_ENVS"
        --max-request-bytes "$$COVRL_MAX_REQUEST_BYTES" --log-level "$$COVRL_LOG_LEVEL"
    environment:
      COVRL_CONNECT: ${COVRL_CONNECT:-tcp/router:7447}
      COVRL_ZENOH_CONFIG: ${COVRL_ZENOH_CONFIG:-/opt/covrl/deploy/zenoh/client.json5}
      COVRL_MAX_SESSIONS: ${COVRL_MAX_SESSIONS:-64}
      COVRL_MAX_ENVS: ${COVRL_MAX_ENVS:-1024}
      COVRL_MAX_REQUEST_BYTES: ${COVRL_MAX_REQUEST_BYTES:-4194304}
      COVRL_LOG_LEVEL: ${COVRL_LOG_LEVEL:-info}
    depends_on:
      - router
    restart: unless-stopped
    healthcheck:
      # Healthy when this simulator is listed through the router.
      test:
        - CMD-SHELL
        - >-
          covrl sim list --zenoh-config "$$COVRL_ZENOH_CONFIG" --connect "$$COVRL_CONNECT"
          | grep -q "^sim-$$(hostname) "
      # Generous timeout and start period: on a busy 2-core host a Python start alone took 20-30 s.
      interval: 15s
      timeout: 60s
      retries: 3
      start_period: 180s

  trainer:
    <<: *covrl
    # --all-sims: the environments are split over every simulator found when training starts
    # (all replicas of `sim` are healthy by then), so COVRL_N_ENVS must be at least their number.
    # The run directory is /runs/$COVRL_RUN, by default a new <algo>-<timestamp> per start
    # (recorded in /tmp/covrl-run for the health check).
    # COVRL_TRAIN_ARGS adds any other `covrl train` options, e.g. "--set n_steps=256 --seed 1".
    command:
      - sh
      - -c
      - >-
        run="/runs/$${COVRL_RUN:-$$COVRL_ALGO-$$(date +%Y%m%d-%H%M%S)}" && echo "$$run" >/tmp/covrl-run &&
        exec covrl train --zenoh-config "$$COVRL_ZENOH_CONFIG" --connect "$$COVRL_CONNECT" --all-sims --algo "$$COVRL_ALGO"
        --obstacles "$$COVRL_OBSTACLES" --steps "$$COVRL_STEPS" --n-envs "$$COVRL_N_ENVS"
        --device cpu --out "$$run" $$COVRL_TRAIN_ARGS
    environment:
      COVRL_CONNECT: ${COVRL_CONNECT:-tcp/router:7447}
      COVRL_ZENOH_CONFIG: ${COVRL_ZENOH_CONFIG:-/opt/covrl/deploy/zenoh/client.json5}
      COVRL_ALGO: ${COVRL_ALGO:-ppo}
      COVRL_OBSTACLES: ${COVRL_OBSTACLES:-0}
      COVRL_STEPS: ${COVRL_STEPS:-500000}
      COVRL_N_ENVS: ${COVRL_N_ENVS:-8}
      COVRL_RUN: ${COVRL_RUN:-}
      COVRL_TRAIN_ARGS: ${COVRL_TRAIN_ARGS:-}
    volumes:
      - runs:/runs
    depends_on:
      sim:
        condition: service_healthy
    # A finished run exits 0 and stays down; a lost simulator stops it with exit code 2 and
    # a resume command in its log (docker compose logs trainer).
    restart: "no"
    healthcheck:
      # Healthy once this run's directory holds its settings (written when training starts).
      test: ["CMD-SHELL", "test -f \"$$(cat /tmp/covrl-run)/settings.json\""]
      interval: 30s
      timeout: 30s
      retries: 3
      start_period: 180s

volumes:
  runs:
