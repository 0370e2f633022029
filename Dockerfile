# An image that runs v360-build. Same install as the README: a Python 3.11 venv and `pip install .`.
FROM python:3.11-slim-bookworm
# build-essential: pydensecrf2 compiles at install time; the rest are Blender's (bpy) runtime libraries.
RUN apt-get update && apt-get install -y --no-install-recommends \
        build-essential libx11-6 libxext6 libxrender1 libxxf86vm1 libxfixes3 libxi6 libxkbcommon0 libsm6 \
        libice6 libgl1 libegl1 libgomp1 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/v360
COPY . .
RUN python -m venv /opt/venv && /opt/venv/bin/pip install --no-cache-dir .
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /work
# Example: docker run -v $PWD/out:/work/out v360 --buildings /opt/v360/manifests/demo.txt \
#          --config /opt/v360/manifests/demo_config.toml
ENTRYPOINT ["v360-build"]
CMD ["--buildings", "/opt/v360/manifests/demo.txt", "--config", "/opt/v360/manifests/demo_config.toml"]
