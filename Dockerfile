# One image for every mpccsas node (router, base station, dummy, vehicle, key provisioning, the
# SUMO demo); docker-compose.yml runs it once per node.
#
#   docker build -t mpccsas:dev .                       # python:3.11-slim, packages from PyPI
#
# With no image registry and no package index (what scripts/compose-check does):
#
#   pip wheel . 'setuptools>=77' wheel -w wheels        # on the host: every wheel the install needs
#   docker build -t mpccsas:dev --build-arg BASE=mpccsas-base:local --build-arg WHEELS=wheels .
#
# BASE must have python3 (3.11, with venv) and, for SUMO, the libraries installed below; a base
# made by mmdebstrap gets them at creation time (scripts/compose-check), so nothing is fetched.
ARG BASE=python:3.11-slim

# ---- build: the package and its dependencies into a venv (wheels only, nothing to compile)
FROM ${BASE} AS build
# A folder of wheels in the build context; empty: install from the package index.
ARG WHEELS=
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
# COPY needs one source that exists: pyproject.toml stands in when WHEELS is empty.
COPY pyproject.toml ${WHEELS} /wheels/
# The dependencies first, in a layer of their own, so a change to the code does not reinstall
# them. A venv, not the system site: Debian's python refuses pip installs (externally managed).
RUN python3 -m venv /opt/mpccsas \
    && python3 -c 'import tomllib; print(*tomllib.load(open("/wheels/pyproject.toml", "rb"))["project"]["dependencies"], sep="\n")' \
        >/tmp/requirements.txt \
    && if ls /wheels/*.whl >/dev/null 2>&1; then set -- --no-index --find-links /wheels; fi \
    && /opt/mpccsas/bin/pip install "$@" -r /tmp/requirements.txt
WORKDIR /src
COPY pyproject.toml README.md ./
COPY mpccsas ./mpccsas
COPY nodes ./nodes
RUN if ls /wheels/*.whl >/dev/null 2>&1; then set -- --no-index --find-links /wheels; fi \
    && /opt/mpccsas/bin/pip install "$@" --no-deps .

# ---- the image: the venv, the configs, SUMO's runtime libraries, an unprivileged user
FROM ${BASE}
# PATH in full: an imported base (docker import) has no ENV of its own to extend.
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/mpccsas/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin

# The SUMO wheels' binaries and libsumo link against X11, GL and libatomic (ImportError
# libX11.so.6 in `mpccsas bridge`, emissionsMap exit 127 on libatomic.so.1 without them). Only
# what the base lacks is fetched, so a base that has them builds offline.
RUN missing=""; \
    for pair in libX11.so.6:libx11-6 libXext.so.6:libxext6 libXrender.so.1:libxrender1 \
                libGL.so.1:libgl1 libatomic.so.1:libatomic1; do \
        ldconfig -p | grep -q "${pair%%:*} " || missing="$missing ${pair#*:}"; \
    done; \
    if [ -n "$missing" ]; then \
        apt-get update && apt-get install -y --no-install-recommends $missing \
        && rm -rf /var/lib/apt/lists/*; \
    fi

COPY --from=build /opt/mpccsas /opt/mpccsas

# Scenarios and zenoh configs, read by the nodes at /app/configs (the working directory).
WORKDIR /app
COPY configs ./configs

# Run unprivileged, with a home it may write (SUMO emission curves are cached in ~/.cache).
# /keys is where the provision service writes key files (a named volume mounted there starts
# out owned by this user).
RUN useradd --system --uid 10001 --user-group --create-home --home-dir /home/mpccsas \
        --shell /usr/sbin/nologin mpccsas \
    && mkdir -p /keys \
    && chown mpccsas:mpccsas /keys \
    && chmod 700 /keys
ENV HOME=/home/mpccsas
USER mpccsas

ENTRYPOINT ["mpccsas"]
CMD ["--help"]
