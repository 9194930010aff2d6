# api + worker sharing one data folder; `--profile postgres` adds PostgreSQL.
# With the postgres profile set E4P_DATABASE_URL=postgresql+psycopg://e4p:e4p@postgres:5432/e4p
# (in .env or the shell) so that both services use it; by default they share SQLite in /data.
x-e4p: &e4p
  build: .
  image: e4p:latest
  # started again when they exit: an api that came up before PostgreSQL was ready, a host reboot
  restart: unless-stopped
  # an init as PID 1 (tini): it reaps what job processes leave behind (torchrun's ranks, when a job
  # process dies under them), which e4p itself as PID 1 would keep as zombies, and forwards SIGTERM
  init: true
  volumes: ["e4p-data:/data"]
  environment:
    E4P_DATA_DIR: /data
    E4P_DATABASE_URL: ${E4P_DATABASE_URL:-}
    E4P_ADMIN_KEY: ${E4P_ADMIN_KEY:-}
    E4P_MAX_UPLOAD_BYTES: ${E4P_MAX_UPLOAD_BYTES:-21474836480}
    E4P_UPLOAD_EXPIRY_HOURS: ${E4P_UPLOAD_EXPIRY_HOURS:-168}
    E4P_ROOT_PATH: ${E4P_ROOT_PATH:-}  # behind a proxy that serves e4p under a path

services:
  api:
    <<: *e4p
    command: ["e4p", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "0"]
    ports: ["8000:8000"]
  worker:
    <<: *e4p
    command: ["e4p", "worker", "--concurrency", "1"]
    depends_on: [api]
    # on a GPU host (NVIDIA Container Toolkit; build with a CUDA torch: TORCH_SPEC in the Dockerfile):
    # deploy: {resources: {reservations: {devices: [{driver: nvidia, count: all, capabilities: [gpu]}]}}}
    # and, to keep it for training while CPU hosts diagnose: e4p worker --kinds train,evaluate
  postgres:
    profiles: ["postgres"]
    image: postgres:15
    environment: {POSTGRES_USER: e4p, POSTGRES_PASSWORD: e4p, POSTGRES_DB: e4p}
    volumes: ["pg-data:/var/lib/postgresql/data"]

volumes:
  e4p-data:
  pg-data:
