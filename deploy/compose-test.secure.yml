# Override used by deploy/compose_test.sh with deploy/docker-compose.secure.yml: covrl's own
# image runs the TLS router, and every service mounts COVRL_ZENOH_DIR (a copy of deploy/zenoh
# with certificates and users made for the test) instead of ./deploy/zenoh. As the router runs
# as the image's user covrl (uid 10001), that copy must be readable by it, the router's key too.

services:
  router:
    image: covrl:${COVRL_TAG:-latest}
    command: ["covrl", "router", "--zenoh-config", "/etc/covrl/zenoh/router-secure.json5"]
    volumes:
      - ${COVRL_ZENOH_DIR:?set COVRL_ZENOH_DIR to a deploy/zenoh copy with certs/ and users.txt}:/etc/covrl/zenoh:ro

  sim:
    volumes:
      - ${COVRL_ZENOH_DIR:?set COVRL_ZENOH_DIR}:/etc/covrl/zenoh:ro

  trainer:
    volumes:
      - ${COVRL_ZENOH_DIR:?set COVRL_ZENOH_DIR}:/etc/covrl/zenoh:ro
