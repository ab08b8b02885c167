# One image for every covrl process: simulator (`covrl sim serve`), trainer (`covrl train`),
# router (`covrl router`) and the tools (`covrl sim list`, `covrl eval`, ...).
#
#   docker build -t covrl .
#   docker run --rm covrl covrl --help
#
# docker-compose.yml runs a router, simulators and a trainer from it; see docs/deployment.md.
#
# Build arguments for hosts without a registry or without PyPI (deploy/compose_test.sh uses them):
# BASE_IMAGE, any image with Python 3.11 whose `pip` is on PATH (deploy/base-image.sh makes one
# from Debian packages); PIP_INDEX_URL, PIP_EXTRA_INDEX_URL, PIP_FIND_LINKS, PIP_TRUSTED_HOST
# (pip's own settings, used while building only) and TORCH_INDEX_URL, the index torch comes from.

ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

# No .pyc files in the image, unbuffered logs (a container's stdout goes straight to `docker logs`).
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# torch first, from the CPU wheel index and pinned: the default index would pull a CUDA build
# several GB large. pyproject.toml pins the same version, so `.[train]` keeps this one.
ARG PIP_INDEX_URL=https://pypi.org/simple
ARG PIP_EXTRA_INDEX_URL=
ARG PIP_FIND_LINKS=
ARG PIP_TRUSTED_HOST=
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
RUN pip install --index-url "$TORCH_INDEX_URL" "torch==$TORCH_VERSION"

# A C++ compiler and Python's headers for torch.compile (PPO's compiled update, trainer/compiled_update.py);
# without them SB3's own update runs, after a warning.
RUN missing=""; command -v g++ >/dev/null 2>&1 || missing="g++"; \
    python -c "import os, sysconfig; raise SystemExit(not os.path.exists(sysconfig.get_paths()['include'] + '/Python.h'))" \
        || missing="$missing python3-dev"; \
    if [ -n "$missing" ]; then \
        apt-get update && apt-get install -y --no-install-recommends $missing && rm -rf /var/lib/apt/lists/*; \
    fi

WORKDIR /opt/covrl
COPY . .
RUN pip install ".[train]" && rm -rf build *.egg-info

# Run as an unprivileged user; training runs and checkpoints go to the /runs volume.
RUN useradd --create-home --uid 10001 --user-group covrl \
    && mkdir -p /runs && chown covrl:covrl /runs
USER covrl
WORKDIR /runs
VOLUME ["/runs"]
EXPOSE 7447/tcp

CMD ["covrl", "--help"]
