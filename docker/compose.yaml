# docker compose -f docker/compose.yaml up --build   ->  http://127.0.0.1:8080 (loopback only)
# OPENGS_VIEWER_TOKEN / OPENGS_EDITOR_TOKEN are passed from the shell when set; otherwise the container prints a
# generated viewer token (docker compose logs viewer).
services:
  viewer:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: opengs-fusion:cpu
    environment: &tokens
      OPENGS_VIEWER_TOKEN: ${OPENGS_VIEWER_TOKEN:-}
      OPENGS_EDITOR_TOKEN: ${OPENGS_EDITOR_TOKEN:-}
    ports:
      - "127.0.0.1:8080:8080"
    restart: unless-stopped
  viewer-cuda:
    profiles: ["cuda"]
    build:
      context: ..
      dockerfile: docker/Dockerfile.cuda
    image: opengs-fusion:cuda
    environment: *tokens
    ports:
      - "127.0.0.1:8080:8080"
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
