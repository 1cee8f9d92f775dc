# exotune on one host: TLS proxy, API (2 uvicorn workers), Celery worker, PostgreSQL, Redis,
# Mosquitto.
# docs/deployment.md explains it and how it grows. Start (from the repository root):
# cp deploy/exotune.env.example deploy/exotune.env, set the passwords, put the broker's password
# file and certificates in deploy/mosquitto/ (its README), then `docker compose up -d --build`.
name: exotune

x-exotune: &exotune
  build:
    context: .
    dockerfile: deploy/Dockerfile
  image: exotune:latest
  env_file: deploy/exotune.env
  restart: unless-stopped
  volumes:
    - exotune-keys:/var/lib/exotune   # the signing key (EXOTUNE_SIGNING_KEY_FILE) lives here

services:
  migrate:
    <<: *exotune
    command: ["exotune", "db", "upgrade"]
    restart: "no"
    depends_on:
      postgres: {condition: service_healthy}

  api:
    <<: *exotune
    # Several worker processes: live events and device wake-ups cross them through Redis.
    command:
      - uvicorn
      - exotune.server.app:create_app
      - --factory
      - --host=0.0.0.0
      - --port=8000
      - --workers=2
      # Forwarded client addresses are believed only from the proxy below
      # (EXOTUNE_TRUSTED_PROXIES, the app's own rule), never from uvicorn's defaults.
      - --no-proxy-headers
      - --no-server-header
    # Not published: clients reach the API only through the proxy (a published port would let
    # anyone send its own X-Forwarded-For past it).
    expose: ["8000"]
    networks: [default, edge]
    # /metrics adds up the workers' counts (prometheus_client multi-process mode); a tmpfs is
    # empty at every start, as that mode needs (docs/deployment.md, Observability).
    environment:
      PROMETHEUS_MULTIPROC_DIR: /run/exotune-metrics
      EXOTUNE_TRUSTED_PROXIES: 172.30.0.10   # the proxy's fixed address on the edge network
    tmpfs: [/run/exotune-metrics]
    depends_on:
      migrate: {condition: service_completed_successfully}
      redis: {condition: service_healthy}
      mosquitto: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz')"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 20s

  # TLS in front of the API (Caddy: automatic certificates for EXOTUNE_SITE_ADDRESS); it sets
  # X-Forwarded-For / -Proto, the only forwarding headers the API believes.
  proxy:
    image: caddy:2
    ports: ["443:443", "80:80"]
    environment:
      EXOTUNE_SITE_ADDRESS: ${EXOTUNE_SITE_ADDRESS:-localhost}
    volumes:
      - ./deploy/Caddyfile:/etc/caddy/Caddyfile:ro
      - caddy-data:/data
    networks:
      edge: {ipv4_address: 172.30.0.10}
    depends_on:
      api: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:2019/config/"]
      interval: 15s
      timeout: 5s
      retries: 5
    restart: unless-stopped

  worker:
    <<: *exotune
    command: ["exotune", "worker", "--concurrency", "2"]
    depends_on:
      migrate: {condition: service_completed_successfully}
      redis: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "celery", "-A", "exotune.server.jobs.celery_app", "inspect", "ping", "--timeout", "5"]
      interval: 30s
      timeout: 10s
      retries: 3
      start_period: 30s

  postgres:
    image: postgres:16
    environment:
      POSTGRES_DB: exotune
      POSTGRES_USER: exotune
      POSTGRES_PASSWORD_FILE: /run/secrets/postgres_password
    secrets: [postgres_password]
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U exotune -d exotune"]
      interval: 5s
      timeout: 5s
      retries: 10
    restart: unless-stopped

  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]   # the job queue survives a restart
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  mosquitto:
    image: eclipse-mosquitto:2
    ports: ["8883:8883"]   # devices, TLS (deploy/mosquitto/README.md)
    volumes:
      - ./deploy/mosquitto/mosquitto.conf:/mosquitto/config/mosquitto.conf:ro
      - ./deploy/mosquitto/exotune.acl:/etc/mosquitto/exotune.acl:ro
      - mosquitto-data:/var/lib/mosquitto
      - ./deploy/mosquitto/exotune.passwd:/etc/mosquitto/exotune.passwd:ro   # mosquitto_passwd file
      - ./deploy/mosquitto/certs:/etc/mosquitto/certs:ro                     # broker.crt, broker.key
    healthcheck:
      test: ["CMD-SHELL", "mosquitto_sub -h 127.0.0.1 -p 1883 -t '$$SYS/broker/uptime' -C 1 -W 3 -u \"$$MQTT_HEALTH_USER\" -P \"$$MQTT_HEALTH_PASSWORD\" || exit 1"]
      interval: 15s
      timeout: 5s
      retries: 5
    env_file: deploy/exotune.env
    restart: unless-stopped

networks:
  default: {}
  edge:   # the proxy and the API; the proxy's address is fixed so the API can name it
    ipam:
      config: [{subnet: 172.30.0.0/24}]

volumes:
  caddy-data:
  exotune-keys:
  postgres-data:
  redis-data:
  mosquitto-data:

secrets:
  postgres_password:
    file: ./deploy/postgres_password.txt   # written by the operator, never committed
