# One image for every mpccsas node (router, base station, dummy, vehicle, key provisioning);
# docker-compose.yml runs it once per node. Build: docker build -t mpccsas:dev .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app

# The package and its dependencies (numpy, scipy, pynacl, eclipse-zenoh, eclipse-sumo, ...:
# all wheels from PyPI, nothing to compile).
COPY pyproject.toml README.md ./
COPY mpccsas ./mpccsas
COPY nodes ./nodes
RUN pip install .

# Scenarios and zenoh configs, read by the nodes at /app/configs (the working directory).
COPY configs ./configs

# Run unprivileged. /keys is where the provision service writes key files (a named volume
# mounted there starts out owned by this user).
RUN useradd --system --uid 10001 --home-dir /app --no-create-home --shell /usr/sbin/nologin mpccsas \
    && mkdir -p /keys \
    && chown mpccsas:mpccsas /keys \
    && chmod 700 /keys
USER mpccsas

ENTRYPOINT ["mpccsas"]
CMD ["--help"]
