"""This host's pip package indexes as ``docker build`` arguments for the covrl Dockerfile.

``pip config list`` (files and ``PIP_*`` variables) names the indexes pip uses here. Web
indexes are passed on as they are; local ones (``file://`` URLs and directories, which a build
cannot see) are served read-only over HTTP on 127.0.0.1, which a ``docker build --network
host`` reaches. Usage::

    python3 deploy/pip_build_args.py --out ARGS_FILE    # serves until SIGTERM/SIGINT

writes ``NAME=VALUE`` lines (one ``--build-arg`` each: ``PIP_INDEX_URL``,
``PIP_EXTRA_INDEX_URL``, ``PIP_FIND_LINKS``, ``PIP_TRUSTED_HOST``, ``TORCH_INDEX_URL``) once
the server is up, then keeps serving until it is stopped. torch is then looked up in this
host's indexes instead of the PyTorch CPU index (which a host may not reach); check the image
for a CUDA build afterwards.
"""

from __future__ import annotations

import argparse
import functools
import http.server
import os
import signal
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from urllib.parse import unquote, urlparse

PYPI = "https://pypi.org/simple"


def read_pip_config(pip_command: list[str]) -> dict[str, list[str]]:
    """Return pip's effective settings here as ``{key: [values]}`` (``index-url``, ...).

    Later sources win for single values (pip reads files, then ``PIP_*`` variables); list
    settings are merged without duplicates. ``PIP_*`` variables are read from the environment
    too, since ``pip config list`` shows only those it was started with.
    """
    try:
        listing = subprocess.run(pip_command + ["config", "list"], check=True, capture_output=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        raise SystemExit(f"pip_build_args.py: cannot run {' '.join(pip_command)} config list ({exc}); pass --pip") from exc
    settings: dict[str, list[str]] = {}
    entries = [line.split("=", 1) for line in listing.splitlines() if "=" in line]
    entries += [(f":env:.{name[4:].lower().replace('_', '-')}", value) for name, value in os.environ.items() if name.startswith("PIP_")]
    for name, value in entries:
        key = name.rsplit(".", 1)[-1]
        values = value.strip().strip("'\"").split()
        if key == "index-url":
            settings[key] = values[-1:]
        else:
            settings.setdefault(key, [])
            settings[key] += [v for v in values if v not in settings[key]]
    return settings


class LocalIndexServer:
    """Serve local index directories read-only on 127.0.0.1, each under its own URL prefix."""

    def __init__(self, port: int = 0) -> None:
        """Prepare an empty server root (a temporary directory of symbolic links) on ``port``.

        :param port: the loopback port (0: any free one). A fixed port keeps the build
            arguments, and so Docker's layer cache, the same from one build to the next.
        """
        self._root = tempfile.TemporaryDirectory(prefix="covrl-pip-index-")
        self._count = 0
        handler = functools.partial(_QuietHandler, directory=self._root.name)
        try:
            self._server = http.server.ThreadingHTTPServer(("127.0.0.1", port), handler)
        except OSError as exc:
            raise SystemExit(f"pip_build_args.py: cannot serve on 127.0.0.1:{port} ({exc}); choose another --port") from exc

    def url_for(self, location: str, index: bool) -> str:
        """Return a URL for ``location`` (a web URL is returned as it is; a local one is served).

        Of a local ``index`` (a simple repository) the parent directory is served, so that its
        relative links (``../../files/x.whl``) still resolve; a find-links directory or file is
        served itself.
        """
        parsed = urlparse(location)
        if parsed.scheme not in ("", "file"):
            return location
        path = Path(unquote(parsed.path)).resolve()
        if not path.exists():
            raise SystemExit(f"pip_build_args.py: pip's configuration names {location}, which does not exist; fix it or remove it")
        self._count += 1
        prefix = f"i{self._count}"
        served = path.parent if index else path
        os.symlink(served, os.path.join(self._root.name, prefix))
        base = f"http://127.0.0.1:{self._server.server_address[1]}/{prefix}"
        if index:
            return f"{base}/{path.name}/"
        return base if path.is_file() else f"{base}/"

    def serve_until_stopped(self) -> None:
        """Serve requests until SIGTERM or SIGINT, then remove the server root."""
        stop = threading.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
        thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        thread.start()
        stop.wait()
        self._server.shutdown()
        self._root.cleanup()


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    """A file handler that logs nothing (pip fetches hundreds of pages)."""

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002 (the base class's name)
        """Drop the access log line."""


def build_args(settings: dict[str, list[str]], server: LocalIndexServer) -> dict[str, str]:
    """Map pip's settings to the Dockerfile's build arguments, serving local indexes."""
    index = server.url_for(settings.get("index-url", [PYPI])[0], index=True)
    extra = [server.url_for(url, index=True) for url in settings.get("extra-index-url", [])]
    links = [server.url_for(url, index=False) for url in settings.get("find-links", [])]
    return {
        "PIP_INDEX_URL": index,
        "PIP_EXTRA_INDEX_URL": " ".join(extra),
        "PIP_FIND_LINKS": " ".join(links),
        "PIP_TRUSTED_HOST": " ".join(settings.get("trusted-host", [])),
        "TORCH_INDEX_URL": index,
    }


def main(argv: list[str] | None = None) -> int:
    """Write the build arguments to ``--out`` and serve the local indexes until stopped."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="file to write NAME=VALUE lines to")
    parser.add_argument("--port", type=int, default=0, help="loopback port of the index server (default: any free one)")
    parser.add_argument("--pip", default=f"{sys.executable} -m pip", help="pip command (default: %(default)s)")
    args = parser.parse_args(argv)
    if not 0 <= args.port <= 65535:
        parser.error(f"--port must be in 0..65535, got {args.port}")
    server = LocalIndexServer(args.port)
    values = build_args(read_pip_config(args.pip.split()), server)
    partial = f"{args.out}.partial"
    with open(partial, "w", encoding="utf-8") as out:
        out.writelines(f"{name}={value}\n" for name, value in values.items())
    os.replace(partial, args.out)
    server.serve_until_stopped()
    return 0


if __name__ == "__main__":
    sys.exit(main())
