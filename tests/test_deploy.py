"""The Docker deployment (Dockerfile, docker-compose.yml), checked without a Docker engine.

- ``docker compose config -q`` (or Debian's ``docker-compose``) validates the compose file
  when one of them is installed; skipped otherwise.
- The compose services' own commands, health checks and environment run as plain processes on
  loopback: ``covrl router`` stands in for the Zenoh router image, then the ``sim`` service's
  command, its health check, and the ``trainer`` service's command for a very short run; and
  two ``sim`` replicas (``--scale sim=2``) that the trainer both uses.
- The pins agree: the router image has the eclipse-zenoh binding's version, and the Dockerfile
  installs the torch that pyproject.toml pins, as a non-root user.
"""

from __future__ import annotations

import importlib.metadata
import re
import shutil
import socket
import subprocess
import time
import tomllib
from pathlib import Path

import pytest
import yaml

from deploy_helpers import REPO_ROOT, CovrlProcess, child_env, covrl_process, start_router  # noqa: F401  (fixture)
from protocol.client import SimClient

COMPOSE_FILE = REPO_ROOT / "docker-compose.yml"
SECURE_OVERRIDE = REPO_ROOT / "deploy" / "docker-compose.secure.yml"
DOCKERFILE = REPO_ROOT / "Dockerfile"
# A training run short enough for the test suite.
SHORT_RUN = {"COVRL_STEPS": "2000", "COVRL_N_ENVS": "2", "COVRL_TRAIN_ARGS": "--set n_steps=64 --seed 0", "COVRL_RUN": "compose-run"}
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

    def health(self, service: str) -> subprocess.CompletedProcess:
        """Run ``service``'s health check (a ``CMD-SHELL`` test) once."""
        test = self.services[service]["healthcheck"]["test"]
        assert test[0] == "CMD-SHELL", test
        return subprocess.run(["sh", "-c", self.localise(test[1])], env=self.environment(service),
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


def test_compose_services_train_together_as_plain_processes(covrl_process, tmp_path: Path):
    """router (``covrl router`` standing in) + the sim service + a short trainer run."""
    _, router_endpoint = start_router(covrl_process)
    runs = tmp_path / "runs"
    runs.mkdir()
    compose = ComposeAsProcesses(
        SHORT_RUN,
        {"/opt/covrl": str(REPO_ROOT), "/runs": str(runs), "/tmp/covrl-run": str(tmp_path / "covrl-run")},
        router_endpoint.split("/", 1)[1],
    )
    sim_id = f"sim-{socket.gethostname()}"

    assert compose.health("sim").returncode != 0, "the sim health check passes with no simulator running"
    sim = compose.start("sim")
    try:
        sim.wait_line(f"covrl-sim {sim_id} ready on ")
        health = compose.health("sim")
        assert health.returncode == 0, health.stdout + health.stderr + sim.output()

        trainer = compose.start("trainer")
        try:
            assert trainer.wait(TRAIN_TIMEOUT) == 0, trainer.output()
        finally:
            trainer.stop()
        run = runs / SHORT_RUN["COVRL_RUN"]
        assert (run / "model.zip").is_file() and (run / "settings.json").is_file(), trainer.output()
        assert compose.health("trainer").returncode == 0
    finally:
        assert sim.stop() == 0, sim.output()


def test_scaled_simulators_all_get_environments(covrl_process, tmp_path: Path):
    """``--scale sim=2``: two replicas of the sim service (distinct host names), one trainer."""
    _, router_endpoint = start_router(covrl_process)
    runs = tmp_path / "runs"
    runs.mkdir()
    paths = {"/opt/covrl": str(REPO_ROOT), "/runs": str(runs), "/tmp/covrl-run": str(tmp_path / "covrl-run")}
    compose = ComposeAsProcesses(SHORT_RUN, paths, router_endpoint.split("/", 1)[1])
    replicas = []
    for n in range(2):
        # Each replica has its own container host name; a `hostname` first on PATH stands in for it.
        bin_dir = tmp_path / f"replica-{n}"
        bin_dir.mkdir()
        (bin_dir / "hostname").write_text(f"#!/bin/sh\necho replica{n}\n")
        (bin_dir / "hostname").chmod(0o755)
        env = compose.environment("sim")
        env["PATH"] = f"{bin_dir}:{env['PATH']}"
        replica = CovrlProcess(compose.command("sim"), env=env, name=f"sim replica {n}")
        replicas.append(replica)
        replica.wait_line(f"covrl-sim sim-replica{n} ready on ")
    try:
        clients = [SimClient(router_endpoint, sim_id=f"sim-replica{n}") for n in range(2)]
        trainer = compose.start("trainer")
        used: set[str] = set()
        try:
            while trainer.process.poll() is None and len(used) < 2:
                used |= {c.sim_id for c in clients if c.status()["load"]["sessions"] > 0}
                time.sleep(0.05)
            assert len(used) == 2 or trainer.wait(TRAIN_TIMEOUT) == 0, trainer.output()
        finally:
            trainer.stop()
            for client in clients:
                client.close()
        assert used == {"sim-replica0", "sim-replica1"}, f"the trainer used only {sorted(used)}"
    finally:
        for replica in replicas:
            replica.stop()
