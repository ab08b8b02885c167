# Override used by deploy/compose_test.sh (`make compose-test`) only: covrl's own image runs the
# router (`covrl router`), for hosts that cannot pull eclipse/zenoh. Users keep docker-compose.yml's
# official router image. The router's port is published on COVRL_ROUTER_BIND:COVRL_ROUTER_PORT
# (the test picks a free loopback port); all traffic stays on the compose network.
#
#   docker compose -f docker-compose.yml -f deploy/compose-test.yml up --scale sim=2

services:
  router:
    image: covrl:${COVRL_TAG:-latest}
    command: ["covrl", "router", "--listen", "tcp/0.0.0.0:7447"]
