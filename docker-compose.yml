# Minimal for now: the pipeline image running the demo. PostgreSQL, the Prefect server and the
# deployments are added with the operations work.
services:
  pipeline:
    build: .
    command: ["./run.sh", "demo"]
    volumes:
      - bliss-data:/app/data
volumes:
  bliss-data: {}
