# Prometheus for the compose deployment: every gspl process serves /metrics on port 9100
# of its own container. Scaled actors (docker compose up --scale actor=N) are found through
# Docker's DNS: the service name "actor" resolves to every replica.
global:
  scrape_interval: 5s
  evaluation_interval: 5s

scrape_configs:
  - job_name: replay
    static_configs:
      - targets: ["replay:9100"]
  - job_name: learner
    static_configs:
      - targets: ["learner:9100"]
  - job_name: actor
    dns_sd_configs:
      - names: ["actor"]
        type: A
        port: 9100
        refresh_interval: 10s
