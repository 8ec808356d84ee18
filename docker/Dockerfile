# vststream daemon image: slim, non-root, exec-form entrypoint (PID 1 gets SIGTERM), health check.
# Build from the repository root:  docker build -f docker/Dockerfile -t vststream .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# numpy, scipy, lxml, numba and orjson ship manylinux wheels: no compiler needed.
WORKDIR /opt/vststream
COPY pyproject.toml README.md ./
COPY vststream ./vststream
COPY simulators ./simulators
RUN pip install ".[serial,can]" \
    && useradd --system --uid 10001 --home-dir /nonexistent --shell /usr/sbin/nologin vststream \
    && mkdir -p /etc/vststream /var/lib/vststream \
    && chown vststream /var/lib/vststream

USER vststream
# numba's cache must be writable by the non-root user
ENV NUMBA_CACHE_DIR=/tmp/numba-cache
EXPOSE 8765/tcp 9000/udp
VOLUME ["/var/lib/vststream"]
STOPSIGNAL SIGTERM

HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8765/healthz', timeout=2).status == 200 else 1)"]

# Defaults: the simulated demo subject on 0.0.0.0:8765. Mount a config at /etc/vststream/vststream.toml
# and pass "--config /etc/vststream/vststream.toml" (or set VSTSTREAM_CONFIG) to run anything else.
ENTRYPOINT ["vststream", "serve"]
CMD ["--ws", "0.0.0.0:8765", "--log-format", "json"]
