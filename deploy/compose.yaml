# gspl deployed with Docker Compose: a Zenoh router (gspl router), replay, learner, N actors, Prometheus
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
# GSPL_PRESET (default cpu).
#
# Security: run `sh deploy/make-secrets.sh` once first. It writes deploy/secrets/ (ignored
# by git): a CA and the router's TLS certificate, one Zenoh password per role and the
# Ed25519 key pairs of the learner and replay; compose hands them to the services as Docker
# secrets, each private key only to its own role. The router
# (`gspl router`) accepts only TLS connections from those users and applies the run's
# access control: only replay serves the episode and sample queries, only the learner
# puts weights, actors may only insert episodes, read weights and report stats. The
# learner signs its weights with its private key and actors, holding only the public key,
# apply only signed weights; replay signs its replies, which the learner and actors check.
# Secret files are bind-mounted as they are: make them readable by uid 1000 (the image's
# user), e.g. run make-secrets.sh as that user.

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

services:
  zenohd:
    <<: *gspl
    depends_on: {}
    volumes: []
    command:
      - router
      - --run=${GSPL_RUN:-compose}
      - --listen=tls/0.0.0.0:7447
      - --users=/run/secrets/zenoh_users
      - --tls-cert=/run/secrets/zenoh_router_cert
      - --tls-key=/run/secrets/zenoh_router_key
    secrets: [zenoh_users, zenoh_router_cert, zenoh_router_key]

  replay:
    <<: *gspl
    command:
      - replay
      - --run=${GSPL_RUN:-compose}
      - --preset=${GSPL_PRESET:-cpu}
      - --root=/data/runs
      - --metrics-port=9100
      - --set=cluster.zenoh_router=tls/zenohd:7447
      - --set=cluster.zenoh_tls_ca=/run/secrets/zenoh_ca
    environment:
      GSPL_REPLAY_KEY_FILE: /run/secrets/replay_key
      GSPL_LEARNER_PUB_FILE: /run/secrets/learner_pub
      GSPL_ZENOH_CREDENTIALS_FILE: /run/secrets/zenoh_replay
    secrets: [replay_key, learner_pub, zenoh_ca, zenoh_replay]

  learner:
    <<: *gspl
    restart: on-failure  # it exits 0 once the run's budget is spent and evaluated
    command:
      - learner
      - --run=${GSPL_RUN:-compose}
      - --preset=${GSPL_PRESET:-cpu}
      - --root=/data/runs
      - --metrics-port=9100
      - --set=cluster.zenoh_router=tls/zenohd:7447
      - --set=cluster.zenoh_tls_ca=/run/secrets/zenoh_ca
    environment:
      GSPL_LEARNER_KEY_FILE: /run/secrets/learner_key
      GSPL_REPLAY_PUB_FILE: /run/secrets/replay_pub
      GSPL_ZENOH_CREDENTIALS_FILE: /run/secrets/zenoh_learner
    secrets: [learner_key, replay_pub, zenoh_ca, zenoh_learner]

  actor:
    <<: *gspl
    command:
      - actor
      - --id=auto
      - --run=${GSPL_RUN:-compose}
      - --preset=${GSPL_PRESET:-cpu}
      - --root=/data/runs
      - --metrics-port=9100
      - --set=cluster.zenoh_router=tls/zenohd:7447
      - --set=cluster.zenoh_tls_ca=/run/secrets/zenoh_ca
    environment:
      GSPL_LEARNER_PUB_FILE: /run/secrets/learner_pub
      GSPL_REPLAY_PUB_FILE: /run/secrets/replay_pub
      GSPL_ZENOH_CREDENTIALS_FILE: /run/secrets/zenoh_actor
    secrets: [learner_pub, replay_pub, zenoh_ca, zenoh_actor]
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

secrets:  # made by deploy/make-secrets.sh; never committed
  learner_key:
    file: ./secrets/learner.key
  learner_pub:
    file: ./secrets/learner.pub
  replay_key:
    file: ./secrets/replay.key
  replay_pub:
    file: ./secrets/replay.pub
  zenoh_ca:
    file: ./secrets/ca.pem
  zenoh_router_cert:
    file: ./secrets/router.pem
  zenoh_router_key:
    file: ./secrets/router.key
  zenoh_users:
    file: ./secrets/users.txt
  zenoh_replay:
    file: ./secrets/replay.cred
  zenoh_learner:
    file: ./secrets/learner.cred
  zenoh_actor:
    file: ./secrets/actor.cred
