# driftnav as a BlueOS extension (also runs under plain Docker).
#
# Multi-arch: python:3.11-slim-bookworm is published for amd64, arm64/v8 (Raspberry Pi 4/5) and
# arm/v7 (Pi 3). PyPI has no arm/v7 wheels for numpy/scipy, so that build takes them from
# piwheels (built for Debian bookworm / Python 3.11, the same as this base) plus the OpenBLAS
# they link to. Build all three with:
#   docker buildx build --platform linux/amd64,linux/arm64/v8,linux/arm/v7 -t <you>/blueos-driftnav:0.1.0 .
ARG PYTHON_IMAGE=python:3.11-slim-bookworm
FROM ${PYTHON_IMAGE}

ARG TARGETARCH
ARG TARGETVARIANT
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /src
COPY pyproject.toml README.md ./
COPY agent ./agent
COPY sim ./sim
RUN set -eux; \
    if [ "${TARGETARCH}${TARGETVARIANT}" = "armv7" ]; then \
        apt-get update; \
        apt-get install -y --no-install-recommends libopenblas0-pthread libgfortran5; \
        rm -rf /var/lib/apt/lists/*; \
        export PIP_EXTRA_INDEX_URL=https://www.piwheels.org/simple; \
    fi; \
    pip install ".[web,live]"; \
    cd / && rm -rf /src

# Settings (override with `docker run -e` or the extension's "Custom settings" Env list).
# DRIFTNAV_CONNECT: BlueOS's MAVLink router always runs the "Internal Link" endpoint, a TCP
# server on 127.0.0.1:5777 (BlueOS core/services/ardupilot_manager, default endpoints); with host
# networking the extension reaches it there. Off BlueOS use e.g. udpin:0.0.0.0:14550.
ENV DRIFTNAV_CONNECT=tcp:127.0.0.1:5777 \
    DRIFTNAV_HTTP_PORT=9270 \
    DRIFTNAV_FOXGLOVE_PORT=8765 \
    DRIFTNAV_DATA=/data
# Recordings (MCAP), the summary and an optional driftnav.toml live on the mounted volume.
VOLUME ["/data"]
EXPOSE 9270/tcp 8765/tcp
WORKDIR /data

LABEL version="0.1.0"
LABEL type="tool"
LABEL tags='["navigation", "positioning", "mapping", "data-collection", "ocean-current"]'
LABEL requirements="core >= 1.1"
LABEL authors='[\
    {\
        "name": "driftnav developers",\
        "email": "driftnav@users.noreply.github.com"\
    }\
]'
LABEL company='{\
    "about": "Open-source ocean-current learning and current-compensated navigation",\
    "name": "driftnav",\
    "email": "driftnav@users.noreply.github.com"\
}'
LABEL maintainer='{\
    "about": "Open-source ocean-current learning and current-compensated navigation",\
    "name": "driftnav",\
    "email": "driftnav@users.noreply.github.com"\
}'
LABEL readme="https://raw.githubusercontent.com/driftnav/driftnav/{tag}/docs/onboard.md"
LABEL links='{\
    "website": "https://github.com/driftnav/driftnav",\
    "github": "https://github.com/driftnav/driftnav",\
    "documentation": "https://github.com/driftnav/driftnav/blob/main/docs/onboard.md",\
    "support": "https://github.com/driftnav/driftnav/issues"\
}'
# Docker Engine "container create" JSON (BlueOS docs, Extensions > Metadata): host networking to
# reach the router on 127.0.0.1 and to be found by BlueOS on its port, the data folder bound
# from the BlueOS host, and a budget of one core and 256 MB (bench/onboard.py measures ~100 MB).
LABEL permissions='{\
    "ExposedPorts": {\
        "9270/tcp": {},\
        "8765/tcp": {}\
    },\
    "HostConfig": {\
        "NetworkMode": "host",\
        "Binds": [\
            "/usr/blueos/extensions/driftnav:/data:rw"\
        ],\
        "RestartPolicy": {\
            "Name": "on-failure"\
        },\
        "CpuPeriod": 100000,\
        "CpuQuota": 100000,\
        "Memory": 268435456\
    }\
}'

CMD ["sh", "-c", "mkdir -p \"$DRIFTNAV_DATA/logs\" && exec driftnav run --connect \"$DRIFTNAV_CONNECT\" --log-dir \"$DRIFTNAV_DATA/logs\" --summary-json \"$DRIFTNAV_DATA/summary.json\" $( [ -f \"$DRIFTNAV_DATA/driftnav.toml\" ] && echo --config \"$DRIFTNAV_DATA/driftnav.toml\" ) --http-port \"$DRIFTNAV_HTTP_PORT\" --foxglove-port \"$DRIFTNAV_FOXGLOVE_PORT\""]
