# The pipeline image: the same setup as the README's (./run.sh setup), on Debian with Python 3.11.
FROM python:3.11-slim-bookworm
RUN apt-get update && apt-get install -y --no-install-recommends libusb-1.0-0 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY . /app
RUN ./run.sh setup
ENV PATH=/app/.venv/bin:$PATH
CMD ["./run.sh", "demo"]
