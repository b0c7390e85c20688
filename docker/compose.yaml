# docker compose -f docker/compose.yaml up --build
# Serves the built-in default scene on ws://127.0.0.1:8765 (and /healthz, /metrics).
services:
  avatar-server:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: avatar-server
    ports:
      - "127.0.0.1:8765:8765"   # loopback only on the host; widen deliberately
    restart: unless-stopped
    stop_grace_period: 10s        # more than server.shutdown_timeout_s (5 s)
    # To serve your own scene and record sessions:
    # command: ["serve", "--config", "/config/avatar-server.toml", "--host", "0.0.0.0"]
    # volumes:
    #   - ./avatar-server.toml:/config/avatar-server.toml:ro
    #   - ./sessions:/sessions
    # environment:
    #   AVATAR_SERVER_TOKEN: "change-me-to-a-long-random-string"
