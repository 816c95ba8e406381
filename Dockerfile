# One image for every cofuse service: `docker run cofuse <subcommand> ...` (see compose.yaml).
# The base is pinned to an exact Python release on Debian 12 so a rebuild gets the same system.
FROM python:3.11.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /opt/cofuse

# Dependencies first (pinned in pyproject.toml), so code changes do not reinstall them.
COPY pyproject.toml setup.py README.md ./
COPY shared ./shared
COPY services ./services
RUN pip install . \
    && useradd --system --create-home --groups dialout cofuse \
    && mkdir -p /var/lib/cofuse /data \
    && chown cofuse /var/lib/cofuse /data

# Serial devices are group dialout; the calibration state and recordings live in volumes.
USER cofuse
VOLUME ["/var/lib/cofuse"]
ENTRYPOINT ["cofuse"]
CMD ["--help"]
