# portalfarm on one Docker host: a coordinator and N workers.
#
#   cp docker/.env.example docker/.env        # then set both tokens
#   docker compose -f docker/compose.yaml up -d --build --scale worker=4
#   docker compose -f docker/compose.yaml up -d --scale worker=8   # rescale
#   docker compose -f docker/compose.yaml down                     # keeps the database volume
#
# Dashboard and API: http://localhost:${PORTALFARM_PUBLISH:-8080}/ (client
# token PORTALFARM_TOKEN). tests/deploy.rs starts the binary with exactly
# the command and environment given here, so keep the two in step.

# Shared by both services: one image for every role, built once from the
# repository root.
x-portalfarm: &portalfarm
  image: ${PORTALFARM_IMAGE:-portalfarm:local}
  build:
    context: ..
    dockerfile: docker/Dockerfile
  restart: unless-stopped
  # SIGTERM first: the coordinator finishes requests and flushes its
  # database (usually 2 s; up to its header timeout, 10 s, and its writes'
  # drain, 30 s, on a stalled disk), a worker gives its leases back;
  # SIGKILL only after this.
  stop_signal: SIGTERM
  stop_grace_period: 60s

services:
  coordinator:
    <<: *portalfarm
    command: ["coordinator"]
    environment:
      PORTALFARM_ADDR: 0.0.0.0:8080
      PORTALFARM_DATA: /data
      PORTALFARM_TOKEN: ${PORTALFARM_TOKEN:?set PORTALFARM_TOKEN in docker/.env (see docker/.env.example)}
      PORTALFARM_WORKER_TOKEN: ${PORTALFARM_WORKER_TOKEN:?set PORTALFARM_WORKER_TOKEN in docker/.env (see docker/.env.example)}
      # Ended jobs (their rows, films and scenes) are forgotten this long
      # after they end, so the database volume does not grow forever.
      PORTALFARM_KEEP_FINISHED_SECS: ${PORTALFARM_KEEP_FINISHED_SECS:-2592000}
      RUST_LOG: ${RUST_LOG:-info}
    volumes:
      - coordinator-data:/data
    ports:
      - "${PORTALFARM_PUBLISH:-8080}:8080"
    healthcheck:
      test: ["CMD", "portalfarm-healthcheck"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 20s

  worker:
    <<: *portalfarm
    # --threads defaults to the CPUs the container may use (--cpus counts).
    command: ["worker"]
    environment:
      PORTALFARM_COORDINATOR: http://coordinator:8080
      PORTALFARM_WORKER_TOKEN: ${PORTALFARM_WORKER_TOKEN:?set PORTALFARM_WORKER_TOKEN in docker/.env (see docker/.env.example)}
      RUST_LOG: ${RUST_LOG:-info}
    depends_on:
      coordinator:
        condition: service_healthy
    # The image's HEALTHCHECK applies: a worker is healthy while it can
    # reach its coordinator's /healthz.

volumes:
  coordinator-data:
