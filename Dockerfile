# The pipeline image: exactly the README's setup (./run.sh setup: libusb-1.0-0 with apt, .venv, torch 2.13.0,
# then this project with its test extras), on Debian bookworm with Python 3.11. docker-compose.yml runs every
# service of the pipeline (Prefect server, `bliss serve`, Dask scheduler and workers) from this one image.
FROM python:3.11-slim-bookworm
WORKDIR /app
COPY . /app
# plain PyPI serves the CUDA build of torch: run.sh takes the CPU build from PyTorch's own wheel index (a build
# argument is in the environment of RUN)
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
RUN ./run.sh setup && rm -rf /var/lib/apt/lists/* /root/.cache/pip
ENV PATH=/app/.venv/bin:$PATH \
    ANNY_CACHE_DIR=/app/data/cache/anny \
    WARP_CACHE_PATH=/app/data/cache/warp \
    PREFECT_SERVER_ANALYTICS_ENABLED=false
EXPOSE 4200
CMD ["bliss", "--help"]
