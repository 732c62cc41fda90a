# One process: the service with its SQLite registry and checkpoints on a named volume.
#   docker compose -f docker/compose.single.yaml up --build Set PHASESHIFT_API_KEYS in the environment
# (or an .env file) to enable mutating routes:  PHASESHIFT_API_KEYS=change-me docker compose up
services:
  phaseshift:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "8080:8080"
    environment:
      PHASESHIFT_API_KEYS: ${PHASESHIFT_API_KEYS:-}
      RUST_LOG: info
    volumes:
      - phaseshift-data:/data
    stop_signal: SIGTERM
    stop_grace_period: 30s
    restart: unless-stopped

volumes:
  phaseshift-data:
