# docker compose -f docker/compose.yaml up --build
services:
  mocaplabel:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: mocaplabel
    # Published on the host's loopback only; use "7600:7600/udp" etc. to open them to the network.
    ports:
      - "127.0.0.1:7600:7600/udp"
      - "127.0.0.1:7601:7601"
    environment:
      MOCAPLABEL_CONFIG: /etc/mocaplabel/server.toml
      # The server listens on every interface inside the container: it needs a token, which
      # every client presents too (docs/security.md). `MOCAPLABEL_TOKEN=... docker compose up`.
      MOCAPLABEL_TOKEN: ${MOCAPLABEL_TOKEN:?set MOCAPLABEL_TOKEN, the server's token (docs/security.md)}
    volumes:
      - ./server.toml:/etc/mocaplabel/server.toml:ro
    extra_hosts:
      - "host.docker.internal:host-gateway"
    stop_signal: SIGTERM
    stop_grace_period: 15s
    restart: unless-stopped
