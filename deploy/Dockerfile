# fdi: one image for every process of the emulator (router, world, netem, agent, run).
#   docker build -f deploy/Dockerfile -t fdi .        (from the repository root)
#   docker run --rm fdi --help
# eclipse-zenoh, numpy, scipy, scikit-learn and matplotlib all ship manylinux wheels,
# so no compiler is needed.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg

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
COPY deploy/zenoh-client.json5 deploy/zenoh-router.json5 ./deploy/

# `fdi run --out /runs/NAME` records here: mount a host directory (-v "$PWD/runs:/runs").
RUN mkdir /runs
EXPOSE 7447/tcp
# Every node leaves cleanly (session closed) on SIGINT/SIGTERM.
STOPSIGNAL SIGINT
ENTRYPOINT ["fdi"]
CMD ["--help"]
