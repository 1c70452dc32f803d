# A Prefect server on Postgres and a GPU worker running this project's flows.
#   docker compose -f docker/compose.yaml up -d      (from the repository root)
#   then, with PREFECT_API_URL=http://localhost:4200/api:  prefect deploy --all
# Checkpoints: put them in ./checkpoints (or set LIFT3D_CHECKPOINTS) and point the config's checkpoint settings at
# /checkpoints/...; results land in ./workspace (or LIFT3D_WORKSPACE_DIR).
services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: prefect
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-prefect}
      POSTGRES_DB: prefect
    volumes:
      - postgres:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U prefect"]
      interval: 5s
      timeout: 5s
      retries: 10

  server:
    image: prefecthq/prefect:3.9.4-python3.11
    command: prefect server start --host 0.0.0.0
    environment:
      PREFECT_API_DATABASE_CONNECTION_URL: postgresql+asyncpg://prefect:${POSTGRES_PASSWORD:-prefect}@postgres:5432/prefect
      PREFECT_SERVER_ANALYTICS_ENABLED: "false"
    ports:
      - "4200:4200"
    depends_on:
      postgres:
        condition: service_healthy

  worker:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: lift3d-worker
    command: >
      bash -c "prefect work-pool create lift3d-process --type process --overwrite &&
               prefect gcl create gpu --limit 1 || true;
               prefect worker start --pool lift3d-process"
    environment:
      PREFECT_API_URL: http://server:4200/api
      LIFT3D_GPU_LIMIT: gpu
      LIFT3D_WORKSPACE: /workspace
      LIFT3D_REPO: /opt/lift3d
    volumes:
      - ${LIFT3D_CHECKPOINTS:-./checkpoints}:/checkpoints:ro
      - ${LIFT3D_WORKSPACE_DIR:-./workspace}:/workspace
      - numba-cache:/var/cache/lift3d/numba       # the compiled CPU kernels, kept across containers
    depends_on:
      - server
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

volumes:
  postgres:
  numba-cache:
