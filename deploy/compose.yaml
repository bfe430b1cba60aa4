# gspl deployed with Docker Compose: a Zenoh router, replay, learner, N actors, Prometheus
# and Grafana. Run from the repository root:
#
#   docker compose -f deploy/compose.yaml up --build --scale actor=4
#
# Every gspl service is a Zenoh client of the router (cluster.zenoh_router) and serves
# /metrics on port 9100 of its container. Actor ids: `gspl actor --id auto` takes the
# GSPL_ACTOR_ID variable when set, else the trailing number of the hostname
# (`actor-3` -> 3), else a 31-bit CRC of the hostname. Compose replicas have their
# container id as hostname, so scaled actors get CRC ids: unique with overwhelming
# probability, though not reproducible across re-created containers; start actors by
# hand with GSPL_ACTOR_ID for reproducible seeds. Prometheus (http://localhost:9090)
# finds the replicas through Docker's DNS; Grafana (http://localhost:3000, anonymous
# viewer) has the gspl dashboard provisioned. Settings: GSPL_RUN (default compose),
# GSPL_PRESET (default cpu), ZENOH_VERSION (default 1.10.2, the version of the Python
# binding the project pins).
#
# Weights integrity: the one-shot `secret` service makes the run's secret
# (/data/runs/<run>/secret.key, mode 0600, on the shared `runs` volume) before the others
# start; the learner signs its weights with it and actors apply only signed weights. An actor
# without that volume (another host) takes the same secret as a Docker secret file named by
# GSPL_RUN_SECRET_FILE instead.

x-gspl: &gspl
  image: gspl:latest
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  restart: unless-stopped
  stop_grace_period: 30s
  volumes:
    - runs:/data/runs
  depends_on:
    zenohd:
      condition: service_started
    secret:
      condition: service_completed_successfully

services:
  zenohd:
    image: eclipse/zenoh:${ZENOH_VERSION:-1.10.2}
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    restart: unless-stopped

  secret:
    <<: *gspl
    command:
      - secret
      - --run=${GSPL_RUN:-compose}
      - --root=/data/runs
    restart: "no"
    depends_on: []

  replay:
    <<: *gspl
    command:
      - replay
      - --run=${GSPL_RUN:-compose}
      - --preset=${GSPL_PRESET:-cpu}
      - --root=/data/runs
      - --metrics-port=9100
      - --set=cluster.zenoh_router=tcp/zenohd:7447

  learner:
    <<: *gspl
    restart: on-failure  # it exits 0 once the run's budget is spent and evaluated
    command:
      - learner
      - --run=${GSPL_RUN:-compose}
      - --preset=${GSPL_PRESET:-cpu}
      - --root=/data/runs
      - --metrics-port=9100
      - --set=cluster.zenoh_router=tcp/zenohd:7447

  actor:
    <<: *gspl
    command:
      - actor
      - --id=auto
      - --run=${GSPL_RUN:-compose}
      - --preset=${GSPL_PRESET:-cpu}
      - --root=/data/runs
      - --metrics-port=9100
      - --set=cluster.zenoh_router=tcp/zenohd:7447
    deploy:
      replicas: 2

  prometheus:
    image: prom/prometheus:v2.53.0
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports:
      - "9090:9090"
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.1.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/gspl.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports:
      - "3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped

volumes:
  runs:
