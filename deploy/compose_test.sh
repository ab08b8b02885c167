#!/usr/bin/env bash
# `make compose-test`: build covrl's image and run docker-compose.yml for real on this host,
# then check what a user would, once plainly and once with deploy/docker-compose.secure.yml:
# two simulators become healthy, a short training run exits 0 with its checkpoints and
# TensorBoard logs in the runs volume, `covrl sim list` in a container lists both simulators,
# a simulator killed mid-run stops the trainer with a checkpoint and its resume command, and
# `docker compose down` leaves nothing behind. Prints one line per stage with its duration.
#
# Without registry access: the base image is made by deploy/base-image.sh (reused when it
# exists), pip's indexes come from this host's pip configuration (deploy/pip_build_args.py),
# and covrl's image replaces the router's (deploy/compose-test.yml). Needs root (it installs
# docker.io, docker-compose and debootstrap when missing and starts dockerd when none runs).
#
# Settings: COMPOSE_TEST_STEPS (training steps, default 4096), COMPOSE_TEST_SECURE=0 skips the
# secure set-up, BASE_IMAGE (default covrl-base:<release>), PYTHON (default python3),
# COMPOSE_TEST_INDEX_PORT (loopback port serving local pip indexes to the build, default 38741).
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
repo=$(dirname "$here")
project=covrl-compose-test
tag=compose-test
steps=${COMPOSE_TEST_STEPS:-4096}
python=${PYTHON:-python3}
started=$(date +%s)
work=$(mktemp -d /tmp/covrl-compose-test.XXXXXX)
index_server_pid=""
files=()

die() { echo "compose-test: FAILED: $*" >&2; exit 1; }
log() { echo "compose-test: $*"; }

# ------------------------------------------------------------------------ stages and clean-up

stage_name=""
stage_start=0
stage() { stage_name=$1; stage_start=$(date +%s); log "stage $stage_name ..."; }
done_stage() { log "stage $stage_name: ok in $(($(date +%s) - stage_start)) s${1:+ ($1)}"; }

compose() { docker-compose -p "$project" "${files[@]}" "$@"; }

cleanup() {
    local code=$?
    [ -z "$index_server_pid" ] || kill "$index_server_pid" 2>/dev/null || true
    if [ "${#files[@]}" -gt 0 ]; then
        [ "$code" -eq 0 ] || { log "logs of the failed stage ($stage_name):"; compose logs --no-color --tail 30 2>&1 | tail -n 80 || true; }
        compose down -v --remove-orphans >/dev/null 2>&1 || true
    fi
    leftover=$(docker ps -aq --filter "label=com.docker.compose.project=$project" 2>/dev/null || true)
    [ -z "$leftover" ] || docker rm -f $leftover >/dev/null 2>&1 || true
    rm -rf "$work"
    if [ "$code" -eq 0 ]; then
        log "PASSED in $(($(date +%s) - started)) s"
    else
        log "FAILED in stage $stage_name after $(($(date +%s) - started)) s"
    fi
}
trap cleanup EXIT

# ------------------------------------------------------------------------ tools and engine

need_tools() {
    local missing=()
    command -v docker >/dev/null && { docker info >/dev/null 2>&1 || command -v dockerd >/dev/null; } || missing+=(docker.io)
    command -v docker-compose >/dev/null || missing+=(docker-compose)
    command -v debootstrap >/dev/null || missing+=(debootstrap)
    command -v openssl >/dev/null || missing+=(openssl)
    if [ "${#missing[@]}" -gt 0 ]; then
        [ "$(id -u)" -eq 0 ] || die "missing ${missing[*]}; install them (apt-get install ${missing[*]}) or run as root"
        log "installing ${missing[*]}"
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
    fi
    if ! docker info >/dev/null 2>&1; then
        command -v dockerd >/dev/null || die "no Docker engine answers and dockerd is missing: apt-get install docker.io"
        log "starting dockerd (log: /var/log/dockerd.log)"
        setsid dockerd >>/var/log/dockerd.log 2>&1 < /dev/null &
        for _ in $(seq 60); do docker info >/dev/null 2>&1 && break; sleep 1; done
        docker info >/dev/null 2>&1 || die "dockerd did not start; see /var/log/dockerd.log"
    fi
}

# ------------------------------------------------------------------------ images

build_image() {
    local args_file=$work/build-args build_args=()
    # A fixed port keeps the build arguments, and so the cached torch layer, from build to build.
    "$python" "$here/pip_build_args.py" --port "${COMPOSE_TEST_INDEX_PORT:-38741}" --out "$args_file" &
    index_server_pid=$!
    for _ in $(seq 120); do [ -f "$args_file" ] && break; kill -0 "$index_server_pid" 2>/dev/null || break; sleep 0.5; done
    [ -f "$args_file" ] || die "pip_build_args.py wrote no build arguments"
    while IFS= read -r line; do build_args+=(--build-arg "$line"); done <"$args_file"
    DOCKER_BUILDKIT=0 docker build --force-rm --network host --build-arg "BASE_IMAGE=$base" "${build_args[@]}" \
        -t "covrl:$tag" "$repo" >"$work/build.log" 2>&1 || { tail -n 30 "$work/build.log" >&2; die "docker build failed"; }
    kill "$index_server_pid" && wait "$index_server_pid" 2>/dev/null || true
    index_server_pid=""
    local cuda
    cuda=$(docker run --rm "covrl:$tag" python -c "import torch; print(torch.__version__, torch.version.cuda)")
    case $cuda in *" None") ;; *) die "the image holds a CUDA torch ($cuda); give the build a CPU torch index" ;; esac
    size=$(docker image inspect --format '{{.Size}}' "covrl:$tag" | awk '{ printf "%.2f GB", $1 / 1e9 }')
}

# ------------------------------------------------------------------------ checks

container_of() { compose ps -q "$1" | head -n 1; }

wait_healthy() {
    local ids id status deadline=$(($(date +%s) + 300))
    ids=$(compose ps -q sim)
    [ "$(echo "$ids" | wc -w)" -eq 2 ] || die "expected 2 simulator containers, found: $ids"
    for id in $ids; do
        while status=$(docker inspect --format '{{.State.Health.Status}}' "$id") && [ "$status" != healthy ]; do
            [ "$(date +%s)" -lt "$deadline" ] || die "simulator $id is $status after 300 s"
            sleep 3
        done
    done
}

in_runs() { docker run --rm -v "${project}_runs:/runs" "covrl:$tag" sh -c "$1"; }

# the trainer's settings for one run: COVRL_RUN, then its steps
trainer_env() {
    export COVRL_RUN=$1 COVRL_STEPS=$2 COVRL_N_ENVS=2 COVRL_TRAIN_ARGS="--seed 1 --set n_steps=256 --save-every 1024"
}

run_stack() {
    local kind=$1 trainer code out sims listed victim
    stage "stack up ($kind)"
    trainer_env train "$steps"
    compose up -d --no-build --scale sim=2 >"$work/up.log" 2>&1 || { cat "$work/up.log" >&2; die "docker-compose up failed"; }
    wait_healthy
    done_stage "router, 2 healthy simulators, trainer started"

    stage "training ($kind)"
    trainer=$(container_of trainer)
    code=$(timeout 1200 docker wait "$trainer") || die "the trainer did not finish within 1200 s"
    [ "$code" -eq 0 ] || { docker logs --tail 30 "$trainer" >&2; die "the trainer exited with $code"; }
    out=$(in_runs 'ls /runs/train/checkpoints/*.zip /runs/train/model.zip && ls /runs/train/tb/events.out.tfevents.*')
    echo "$out" | grep -q 'checkpoints/.*\.zip' || die "no checkpoint in the runs volume: $out"
    echo "$out" | grep -q 'events.out.tfevents' || die "no TensorBoard log in the runs volume: $out"
    sims=$(for id in $(compose ps -q sim); do echo "sim-$(docker inspect --format '{{.Config.Hostname}}' "$id")"; done | sort)
    listed=$(compose run --rm --no-deps trainer sh -c 'covrl sim list --zenoh-config "$COVRL_ZENOH_CONFIG" --connect "$COVRL_CONNECT"' \
        2>/dev/null | awk '/^sim-/ { print $1 }' | sort)
    [ "$listed" = "$sims" ] || die "covrl sim list shows [$listed], expected [$sims]"
    done_stage "$steps steps, exit 0, $(echo "$out" | grep -c 'checkpoints/') checkpoints + TensorBoard events; sim list: $(echo $listed)"

    stage "fault ($kind)"
    trainer_env fault 1000000
    compose up -d --no-build --no-deps trainer >"$work/up.log" 2>&1 || { cat "$work/up.log" >&2; die "restarting the trainer failed"; }
    trainer=$(container_of trainer)
    for _ in $(seq 100); do in_runs 'ls /runs/fault/checkpoints/*.zip' >/dev/null 2>&1 && break; sleep 3; done
    in_runs 'ls /runs/fault/checkpoints/*.zip' >/dev/null 2>&1 || die "the fault run wrote no checkpoint in 300 s"
    victim=$(compose ps -q sim | head -n 1)
    docker kill "$victim" >/dev/null
    code=$(timeout 300 docker wait "$trainer") || die "the trainer did not stop within 300 s of losing a simulator"
    docker logs "$trainer" >"$work/fault.log" 2>&1
    [ "$code" -eq 2 ] || { tail -n 20 "$work/fault.log" >&2; die "the trainer exited with $code after losing a simulator, expected 2"; }
    resume=$(grep -o 'covrl train --resume [^ ]*' "$work/fault.log" | tail -n 1)
    [ -n "$resume" ] || { tail -n 20 "$work/fault.log" >&2; die "the trainer printed no resume command"; }
    in_runs "test -f ${resume#covrl train --resume }" || die "the checkpoint to resume from is missing: $resume"
    done_stage "trainer exit 2 after docker kill of a simulator; kept: ${resume#covrl train --resume }"

    stage "down ($kind)"
    compose down -v --remove-orphans >"$work/down.log" 2>&1 || { cat "$work/down.log" >&2; die "docker-compose down failed"; }
    [ -z "$(docker ps -aq --filter "label=com.docker.compose.project=$project")" ] || die "containers left after down"
    [ -z "$(docker volume ls -q --filter "label=com.docker.compose.project=$project")" ] || die "volumes left after down"
    [ -z "$(docker network ls -q --filter "label=com.docker.compose.project=$project")" ] || die "networks left after down"
    done_stage "no container, volume or network left"
}

# ------------------------------------------------------------------------ main

cd "$repo"
stage setup
need_tools
done_stage "$(docker version --format 'engine {{.Server.Version}}'), $(docker-compose version --short 2>/dev/null | sed 's/^/compose /')"

stage base
base=${BASE_IMAGE:-covrl-base:$(. /etc/os-release && echo "$VERSION_CODENAME")}
base_note=$("$here/base-image.sh" "$base" | tail -n 1)
done_stage "$base_note"

stage image
build_image
done_stage "covrl:$tag, $size"

# The router's port goes to a free loopback port, never 7447 (other processes may use it).
export COVRL_TAG=$tag COVRL_ROUTER_BIND=127.0.0.1
COVRL_ROUTER_PORT=$("$python" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
export COVRL_ROUTER_PORT

files=(-f docker-compose.yml -f deploy/compose-test.yml)
compose down -v --remove-orphans >/dev/null 2>&1 || true  # leftovers of an interrupted run
run_stack plain

if [ "${COMPOSE_TEST_SECURE:-1}" = 1 ]; then
    export COVRL_ZENOH_DIR=$work/zenoh
    cp -r deploy/zenoh "$COVRL_ZENOH_DIR"
    rm -rf "$COVRL_ZENOH_DIR/certs" && sh deploy/zenoh/make-certs.sh "$COVRL_ZENOH_DIR/certs" router localhost >/dev/null
    cp deploy/zenoh/users.txt.example "$COVRL_ZENOH_DIR/users.txt"
    chown -R 10001:10001 "$COVRL_ZENOH_DIR" && chmod 755 "$work"  # the image's user covrl reads it
    files=(-f docker-compose.yml -f deploy/docker-compose.secure.yml -f deploy/compose-test.yml -f deploy/compose-test.secure.yml)
    run_stack secure
fi
