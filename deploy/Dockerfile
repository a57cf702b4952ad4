# VeriROS CA server image. Build from the repository root:
#   docker build -f deploy/Dockerfile -t veriros-ca .
#   docker run -d -p 8080:8080 -v veriros-data:/var/lib/veriros veriros-ca
# The data directory (database, signing keys, audit log) is a volume; the process runs as an unprivileged
# user; the health check asks /readyz (database writable, signing key loaded, worker lease and lag).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

RUN groupadd --system --gid 10001 veriros \
 && useradd --system --uid 10001 --gid veriros --home-dir /var/lib/veriros --shell /usr/sbin/nologin veriros \
 && install -d -o veriros -g veriros -m 0700 /var/lib/veriros

WORKDIR /opt/veriros
COPY pyproject.toml README.md alembic.ini ./
COPY app ./app
COPY clients ./clients
COPY migrations ./migrations
RUN pip install . && veriros --version

USER veriros:veriros
ENV VERIROS_DATA_DIR=/var/lib/veriros
VOLUME ["/var/lib/veriros"]
EXPOSE 8080

HEALTHCHECK --interval=15s --timeout=5s --start-period=30s --retries=3 \
  CMD ["python", "-c", "import sys, urllib.request as u\ntry:\n    sys.exit(0 if u.urlopen('http://127.0.0.1:8080/readyz', timeout=4).status == 200 else 1)\nexcept Exception:\n    sys.exit(1)"]

STOPSIGNAL SIGTERM
ENTRYPOINT ["veriros"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8080"]
