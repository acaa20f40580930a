# mocaplabel streaming server.
#   docker build -f docker/Dockerfile -t mocaplabel .        (from the repository root)
#   docker run --rm -e MOCAPLABEL_TOKEN=... -p 127.0.0.1:7600:7600/udp -p 127.0.0.1:7601:7601 mocaplabel
# or `MOCAPLABEL_TOKEN=... docker compose -f docker/compose.yaml up`. Settings: flags after the image name
# (`mocaplabel serve --help`), MOCAPLABEL_* variables, or a TOML file named by MOCAPLABEL_CONFIG.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /opt/mocaplabel
COPY pyproject.toml README.md ./
COPY src ./src
RUN pip install . \
    && useradd --create-home --uid 10001 --shell /usr/sbin/nologin mocaplabel

USER mocaplabel
# Inside the container the server must listen on every interface to be reachable through the
# published ports; publish them on the host's loopback (as compose.yaml does) to keep the
# default "this machine only". Listening beyond loopback, the server refuses to start without a
# token (MOCAPLABEL_TOKEN, which the health check presents too; docs/security.md).
ENV MOCAPLABEL_HOST=0.0.0.0 \
    MOCAPLABEL_UDP_PORT=7600 \
    MOCAPLABEL_WS_PORT=7601

# 7600/udp: frame ingest; 7601/tcp: WebSocket control, ingest and subscriptions.
EXPOSE 7600/udp 7601/tcp

HEALTHCHECK --interval=30s --timeout=10s --start-period=10s --retries=3 \
    CMD ["python", "-m", "mocaplabel.server.health"]

ENTRYPOINT ["mocaplabel", "serve"]
