# fdi: one image for every process of the emulator (router, world, netem, record, agent, run).
#   docker build -f deploy/Dockerfile -t fdi .        (from the repository root)
#   docker run --rm fdi --help
# eclipse-zenoh, numpy, scipy, scikit-learn, matplotlib and cryptography all ship
# manylinux wheels, so no compiler is needed. fdi's own compiled kernels
# (fdi.core._kernels) need a C compiler and Python's headers, which these base images
# lack: the install leaves them out, and the same operations run in Python (the same
# bits, slower). Where no image registry is reachable, build
# from a local base (deploy/local-engine.sh base makes one):
#   docker build --build-arg BASE_IMAGE=fdi-base:bookworm -f deploy/Dockerfile -t fdi .
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg \
    MPLCONFIGDIR=/tmp/matplotlib

WORKDIR /app
# Only what the package needs (see also deploy/Dockerfile.dockerignore).
COPY pyproject.toml README.md ./
COPY fdi ./fdi
# The installed package is the only copy: drop the sources and build leftovers.
RUN pip install . && rm -rf fdi build fdi.egg-info
# Scenario examples and the Zenoh configs, usable as relative paths from /app:
#   docker run --rm fdi world --scenario examples/two-stops.toml ...
#   docker run --rm fdi agent --id 0 --zenoh-config deploy/zenoh-client.json5
COPY examples ./examples
COPY deploy/*.json5 ./deploy/

# Not root: every node runs as fdi (uid 1000; compose may set another with `user:`).
# `fdi record --out /runs/NAME` and `fdi run --out /runs/NAME` write here: mount a host
# directory the user can write (-v "$PWD/runs:/runs").
RUN useradd --create-home --uid 1000 --user-group fdi && mkdir /runs && chown fdi:fdi /runs
USER fdi
EXPOSE 7447/tcp
# Every node leaves cleanly (session closed) on SIGINT/SIGTERM.
STOPSIGNAL SIGINT
ENTRYPOINT ["fdi"]
CMD ["--help"]
