"""The Docker deployment (Dockerfile, docker-compose.yml), checked without a Docker engine.

- ``docker compose config -q`` (or Debian's ``docker-compose``) validates the compose file
  when one of them is installed; skipped otherwise.
- The compose services' own commands, health checks and environment run as plain processes on
  loopback, once for the module (``--scale sim=2``): ``covrl router`` stands in for the Zenoh
  router image, then two replicas of the ``sim`` service (each with its own host name) and
  their health checks, and the ``trainer`` service's command for a very short run that uses both.
- The pins agree: the router image has the eclipse-zenoh binding's version, and the Dockerfile
  installs the torch that pyproject.toml pins, as a non-root user.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import re
import shutil
import subprocess
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

from deploy_helpers import REPO_ROOT, CovrlProcess, child_env, module_processes, start_router  # noqa: F401  (fixture)

COMPOSE_FILE = REPO_ROOT / "docker-compose.yml"
SECURE_OVERRIDE = REPO_ROOT / "deploy" / "docker-compose.secure.yml"
DOCKERFILE = REPO_ROOT / "Dockerfile"
# A training run short enough for the test suite.
SHORT_RUN = {"COVRL_STEPS": "512", "COVRL_N_ENVS": "2", "COVRL_TRAIN_ARGS": "--set n_steps=64 --seed 0", "COVRL_RUN": "compose-run"}
TRAIN_TIMEOUT = 120.0


def compose_services() -> dict:
    """The ``services`` of docker-compose.yml, YAML anchors and merge keys resolved."""
    return yaml.safe_load(COMPOSE_FILE.read_text())["services"]


def compose_tool() -> list[str] | None:
    """``docker compose`` when the plugin works, else ``docker-compose``, else None."""
    if shutil.which("docker"):
        probe = subprocess.run(["docker", "compose", "version"], capture_output=True, text=True)
        if probe.returncode == 0:
            return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return None


_VARIABLE = re.compile(r"\$\$|\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?P<dash>:-(?P<default>[^}]*))?\}")


def interpolate(text: str, env: dict[str, str]) -> str:
    """Compose's interpolation, the part docker-compose.yml uses: ``${NAME:-default}``,
    ``${NAME}`` and ``$$`` (a literal ``$`` left for the container's shell)."""

    def replace(match: re.Match) -> str:
        if match.group(0) == "$$":
            return "$"
        value = env.get(match["name"], "")
        return match["default"] if match["dash"] and not value else value

    return _VARIABLE.sub(replace, text)


class ComposeAsProcesses:
    """Turns a compose service into a local process: interpolated, with image paths mapped.

    :param env: the variables compose would read from the shell (the test's overrides)
    :param paths: in-image path -> local path (e.g. ``/opt/covrl`` -> the repository)
    :param router: the local endpoint standing in for ``router:7447``
    """

    def __init__(self, env: dict[str, str], paths: dict[str, str], router_host_port: str) -> None:
        self.env = env
        self.paths = sorted(paths.items(), key=lambda item: -len(item[0]))
        self.router = router_host_port
        self.services = compose_services()

    def localise(self, text: str) -> str:
        """Interpolate ``text`` and map the image's paths and the router's address."""
        text = interpolate(text, self.env).replace("router:7447", self.router)
        for image_path, local_path in self.paths:
            text = text.replace(image_path, local_path)
        return text

    def environment(self, service: str) -> dict[str, str]:
        """The process environment of ``service``: ours plus its ``environment`` section."""
        section = self.services[service].get("environment", {})
        return child_env({name: self.localise(str(value)) for name, value in section.items()})

    def command(self, service: str) -> list[str]:
        """The argv of ``service``'s command."""
        return [self.localise(str(part)) for part in self.services[service]["command"]]

    def start(self, service: str) -> CovrlProcess:
        """Start ``service``'s command as a process."""
        return CovrlProcess(self.command(service), env=self.environment(service), name=f"compose service {service}")

    def health(self, service: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
        """Run ``service``'s health check (a ``CMD-SHELL`` test) once, in ``env`` (default: the
        service's :meth:`environment`)."""
        test = self.services[service]["healthcheck"]["test"]
        assert test[0] == "CMD-SHELL", test
        return subprocess.run(["sh", "-c", self.localise(test[1])], env=env or self.environment(service),
                              capture_output=True, text=True, timeout=60)


# ---------------------------------------------------------------------- the files


def test_compose_file_is_valid():
    tool = compose_tool()
    if tool is None:
        pytest.skip("neither `docker compose` nor `docker-compose` is installed")
    for files, env in (([COMPOSE_FILE], {}), ([COMPOSE_FILE], SHORT_RUN), ([COMPOSE_FILE, SECURE_OVERRIDE], {})):
        check = subprocess.run([*tool, *(f"--file={f}" for f in files), "config", "-q"], cwd=REPO_ROOT,
                               env=child_env(env), capture_output=True, text=True)
        assert check.returncode == 0, check.stderr


def test_router_image_matches_the_zenoh_binding():
    binding = importlib.metadata.version("eclipse-zenoh")
    assert compose_services()["router"]["image"] == f"eclipse/zenoh:{binding}"


def test_dockerfile_pins_cpu_torch_and_drops_root():
    dockerfile = DOCKERFILE.read_text()
    pyproject = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())
    (torch_pin,) = [d for d in pyproject["project"]["optional-dependencies"]["train"] if d.startswith("torch")]
    # The base is a build argument (deploy/base-image.sh makes one without a registry); users get python:3.11-slim.
    (base_arg,) = re.findall(r"^ARG BASE_IMAGE=(\S+)$", dockerfile, flags=re.MULTILINE)
    assert base_arg == "python:3.11-slim"
    assert re.findall(r"^FROM (.+)$", dockerfile, flags=re.MULTILINE) == ["${BASE_IMAGE}"]
    assert f"ARG TORCH_VERSION={torch_pin.split('==')[1]}" in dockerfile
    assert "whl/cpu" in dockerfile and 'pip install ".[train]"' in dockerfile
    users = re.findall(r"^USER (\S+)", dockerfile, flags=re.MULTILINE)
    assert users and users[-1] not in ("root", "0"), users


# ---------------------------------------------------------------------- the services, run here


REPLICAS = ("sim-replica0", "sim-replica1")
# One line of a simulator's log per session that ended: how many environments and steps it had.
SESSION_ENDED = re.compile(r"session \w+ ended \([^)]*\): client=\S+ num_envs=(?P<envs>\d+) steps=(?P<steps>\d+)")


@dataclass
class ComposeRun:
    """What one run of the compose services as plain processes showed (see :func:`compose_run`)."""

    health_before: subprocess.CompletedProcess  # replica 0's sim health check, no simulator running yet
    health: dict[str, subprocess.CompletedProcess]  # each replica's health check once it is ready
    trainer_code: int
    trainer_output: str
    run: Path  # the trainer's run directory
    trainer_health: subprocess.CompletedProcess
    sim_codes: dict[str, int]  # each replica's exit code after SIGTERM
    sim_logs: dict[str, str]


def replica_env(compose: ComposeAsProcesses, bin_dir: Path, hostname: str) -> dict[str, str]:
    """The sim service's environment for the replica whose container host name is ``hostname``
    (a ``hostname`` script first on PATH stands in for the container's)."""
    bin_dir.mkdir()
    (bin_dir / "hostname").write_text(f"#!/bin/sh\necho {hostname}\n")
    (bin_dir / "hostname").chmod(0o755)
    env = compose.environment("sim")
    env["PATH"] = f"{bin_dir}{os.pathsep}{env['PATH']}"
    return env


@pytest.fixture(scope="module")
def compose_run(module_processes, tmp_path_factory: pytest.TempPathFactory) -> ComposeRun:
    """``docker compose up --scale sim=2`` as plain processes, once for the tests of this module:
    ``covrl router`` standing in for the router image, two replicas of the sim service (each
    with its own host name), their health checks, and the trainer service's short run."""
    _, router_endpoint = start_router(module_processes)
    tmp = tmp_path_factory.mktemp("compose")
    runs = tmp / "runs"
    runs.mkdir()
    paths = {"/opt/covrl": str(REPO_ROOT), "/runs": str(runs), "/tmp/covrl-run": str(tmp / "covrl-run")}
    compose = ComposeAsProcesses(SHORT_RUN, paths, router_endpoint.split("/", 1)[1])
    envs = {sim_id: replica_env(compose, tmp / sim_id, sim_id.removeprefix("sim-")) for sim_id in REPLICAS}
    health_before = compose.health("sim", envs[REPLICAS[0]])
    replicas = {sim_id: CovrlProcess(compose.command("sim"), env=env, name=sim_id) for sim_id, env in envs.items()}
    try:
        for sim_id, replica in replicas.items():
            replica.wait_line(f"covrl-sim {sim_id} ready on ")
        health = {sim_id: compose.health("sim", env) for sim_id, env in envs.items()}
        trainer = compose.start("trainer")
        try:
            trainer_code = trainer.wait(TRAIN_TIMEOUT)
        finally:
            trainer.stop()
        trainer_health = compose.health("trainer")
    finally:
        sim_codes = {sim_id: replica.stop() for sim_id, replica in replicas.items()}
    return ComposeRun(
        health_before=health_before, health=health, trainer_code=trainer_code, trainer_output=trainer.output(),
        run=runs / SHORT_RUN["COVRL_RUN"], trainer_health=trainer_health, sim_codes=sim_codes,
        sim_logs={sim_id: replica.log() for sim_id, replica in replicas.items()},
    )  # fmt: skip


def test_compose_services_train_together_as_plain_processes(compose_run: ComposeRun):
    """router + the sim service (health check failing, then passing) + a short trainer run."""
    assert compose_run.health_before.returncode != 0, "the sim health check passes with no simulator running"
    for sim_id, health in compose_run.health.items():
        assert health.returncode == 0, f"{sim_id}: {health.stdout}{health.stderr}{compose_run.sim_logs[sim_id][-3000:]}"
    assert compose_run.trainer_code == 0, compose_run.trainer_output
    run = compose_run.run
    assert (run / "model.zip").is_file() and (run / "settings.json").is_file(), compose_run.trainer_output
    assert compose_run.trainer_health.returncode == 0
    assert compose_run.sim_codes == dict.fromkeys(REPLICAS, 0), compose_run.sim_logs


def test_scaled_simulators_all_get_environments(compose_run: ComposeRun):
    """``--scale sim=2``: the trainer (``--all-sims``) stepped environments on both replicas."""
    assert compose_run.trainer_code == 0, compose_run.trainer_output
    for sim_id, log in compose_run.sim_logs.items():
        sessions = [match.groupdict() for match in SESSION_ENDED.finditer(log)]
        assert any(int(s["envs"]) > 0 and int(s["steps"]) > 0 for s in sessions), f"the trainer did not step {sim_id}:\n{log[-3000:]}"
    settings = json.loads((compose_run.run / "settings.json").read_text())
    assert sorted(sim["id"] for sim in settings["simulators"]) == list(REPLICAS)
