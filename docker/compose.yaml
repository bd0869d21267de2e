# docker compose -f docker/compose.yaml up --build   ->  http://127.0.0.1:8080 (loopback only)
services:
  viewer:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: opengs-fusion:cpu
    ports:
      - "127.0.0.1:8080:8080"
    restart: unless-stopped
  viewer-cuda:
    profiles: ["cuda"]
    build:
      context: ..
      dockerfile: docker/Dockerfile.cuda
    image: opengs-fusion:cuda
    ports:
      - "127.0.0.1:8080:8080"
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
