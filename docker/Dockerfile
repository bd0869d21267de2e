# CPU image: the live viewer on the synthetic room.
#   docker build -f docker/Dockerfile -t opengs-fusion .
#   docker run --rm -e OPENGS_VIEWER_TOKEN=... -p 127.0.0.1:8080:8080 opengs-fusion
FROM python:3.11-slim

# libusb-1.0-0 and libgomp1: Open3D's shared libraries; libgl1/libglib2.0-0: its (headless) rendering deps.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 libgl1 libglib2.0-0 build-essential \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY . /app
# The same install recipe as `make install`; CPU torch wheel.
ENV VENV=/opt/venv \
    TORCH_SPEC="torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu" \
    EXTRAS=""
RUN VENV=$VENV TORCH_SPEC="$TORCH_SPEC" EXTRAS="$EXTRAS" bash scripts/install.sh
ENV PATH=/opt/venv/bin:$PATH \
    OMP_WAIT_POLICY=PASSIVE

EXPOSE 8080
# 0.0.0.0 inside the container needs a token: the entrypoint prints a generated one unless OPENGS_VIEWER_TOKEN /
# OPENGS_EDITOR_TOKEN is passed (docker run -e OPENGS_VIEWER_TOKEN=...), see SECURITY.md
ENTRYPOINT ["sh", "/app/docker/entrypoint.sh"]
CMD ["opengs-fusion", "demo", "--host", "0.0.0.0", "--port", "8080"]
