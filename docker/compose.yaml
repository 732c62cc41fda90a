# The scaled deployment: PostgreSQL (registry and job queue), an S3-compatible object store
# (MinIO; checkpoints and recordings), two PhaseShift replicas and an nginx load balancer in front.
#
#   PHASESHIFT_API_KEYS=change-me docker compose -f docker/compose.yaml up --build
#   curl -s localhost:8080/ready
#
# Each replica keeps only a cache (and resumable fine-tune runs) on its own volume; everything a
# client stores lives in PostgreSQL and the bucket. Replace the postgres and minio services by the
# agency's own servers by changing PHASESHIFT_DATABASE_URL and the AWS_* variables.
x-phaseshift: &phaseshift
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: phaseshift:latest
  environment: &phaseshift-env
    PHASESHIFT_API_KEYS: ${PHASESHIFT_API_KEYS:-}
    PHASESHIFT_DATABASE_URL: postgres://phaseshift:phaseshift@postgres:5432/phaseshift
    PHASESHIFT_OBJECT_STORE_URL: s3://phaseshift/registry
    AWS_ENDPOINT: http://minio:9000
    AWS_ALLOW_HTTP: "true"
    AWS_ACCESS_KEY_ID: phaseshift
    AWS_SECRET_ACCESS_KEY: phaseshift-secret
    AWS_REGION: us-east-1
    RUST_LOG: info
  depends_on:
    postgres:
      condition: service_healthy
    bucket:
      condition: service_completed_successfully
  healthcheck:
    test: ["CMD", "bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/8080 && printf 'GET /ready HTTP/1.0\\r\\n\\r\\n' >&3 && grep -q ' 200 ' <&3"]
    interval: 10s
    timeout: 3s
    retries: 3
  stop_signal: SIGTERM
  stop_grace_period: 30s
  restart: unless-stopped

services:
  postgres:
    image: postgres:16-bookworm
    environment:
      POSTGRES_USER: phaseshift
      POSTGRES_PASSWORD: phaseshift
      POSTGRES_DB: phaseshift
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "phaseshift"]
      interval: 5s
      timeout: 3s
      retries: 10

  minio:
    image: minio/minio:latest
    command: server /data
    environment:
      MINIO_ROOT_USER: phaseshift
      MINIO_ROOT_PASSWORD: phaseshift-secret
    volumes:
      - minio-data:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 3s
      retries: 10

  # Creates the bucket once, then exits.
  bucket:
    image: minio/mc:latest
    depends_on:
      minio:
        condition: service_healthy
    entrypoint: ["/bin/sh", "-c", "mc alias set store http://minio:9000 phaseshift phaseshift-secret && mc mb --ignore-existing store/phaseshift"]

  phaseshift-a:
    <<: *phaseshift
    environment:
      <<: *phaseshift-env
      PHASESHIFT_REPLICA_ID: phaseshift-a
    volumes:
      - phaseshift-a-cache:/data

  phaseshift-b:
    <<: *phaseshift
    environment:
      <<: *phaseshift-env
      PHASESHIFT_REPLICA_ID: phaseshift-b
    volumes:
      - phaseshift-b-cache:/data

  lb:
    image: nginx:1-alpine
    ports:
      - "8080:8080"
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    depends_on:
      phaseshift-a:
        condition: service_healthy
      phaseshift-b:
        condition: service_healthy

volumes:
  postgres-data:
  minio-data:
  phaseshift-a-cache:
  phaseshift-b-cache:
