# One image for tracker-server, registration-service and vicra-sim (docker-compose.yml picks the command).
FROM python:3.11-slim

# open3d-cpu needs libgomp1 (OpenMP) and libusb-1.0-0 at import time.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 \
    && rm -rf /var/lib/apt/lists/*

# Non-root user in dialout, the group that owns /dev/ttyUSB* (gid 20 in the image, as on Debian and Ubuntu
# hosts; the hardware service in docker-compose.yml adds it again with group_add).
RUN useradd --create-home --uid 1000 --groups dialout navreg \
    && mkdir -p /var/lib/navreg/sessions \
    && chown -R navreg:navreg /var/lib/navreg

WORKDIR /app
COPY pyproject.toml README.md ./
COPY protocols ./protocols
COPY tracker_server ./tracker_server
COPY registration_service ./registration_service
COPY vicra_sim ./vicra_sim
COPY navdemo ./navdemo
# crcmod ships its C extension as source: build it (the CRCs are on the per-frame path), then drop the compiler.
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && pip install --no-cache-dir ".[registration]" \
    && python -c "import crcmod._crcfunext" \
    && apt-get purge -y --auto-remove gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*

# Configs (and the ROM files they reference, relative to each config) are read from /app/configs.
COPY configs ./configs
COPY docker-compose.yml ./

USER navreg
ENV PYTHONUNBUFFERED=1
EXPOSE 18944 18945 8765 8766
VOLUME ["/var/lib/navreg/sessions"]
CMD ["tracker-server", "--help"]
