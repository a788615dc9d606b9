# The paper's Section 4 flight as a container stack (docs/docker.md):
#
#   fleet ──MAVLink/UDP──▶ linkemu ──delayed──▶ service ──MQTT──▶ mosquitto
#   (6 fixed-wing SITL)    (link emulator)      (gcs serve)
#
#   docker compose -f docker/compose.yaml up --build
#
# Addressing: vehicle k sends to linkemu:14540+k-1; the emulator forwards link k to
# service:14640+k-1, where `gcs serve --base-port 14640` listens (udpin). Host names are
# the service names on the `formation` network.
#
# Variables (shell or docker/.env): SPEED, sim seconds per wall second for all three
# programs (default 1, real time; they must agree, so it is one variable); DURATION,
# mission seconds the service flies (default 150, the mission's; `inf` flies until
# `docker compose stop`); MQTT_PORT, the broker's port on the host (default 1883).
name: formation

x-formation-image: &formation-image
  image: formation-consensus:local
  init: true                      # tini as PID 1: SIGTERM reaches python, zombies reaped
  networks: [formation]

services:
  mosquitto:
    image: eclipse-mosquitto:2
    volumes:                      # accounts and topic ACL: docs/mqtt.md
      - type: bind
        source: ./mosquitto.conf
        target: /mosquitto/config/mosquitto.conf
        read_only: true
      - type: bind
        source: ./mosquitto.passwd
        target: /mosquitto/config/mosquitto.passwd
        read_only: true
      - type: bind
        source: ./mosquitto.acl
        target: /mosquitto/config/mosquitto.acl
        read_only: true
      - type: bind
        source: ./health.acl
        target: /mosquitto/config/health.acl
        read_only: true
    ports:
      - "${MQTT_PORT:-1883}:1883"   # mosquitto_sub -u monitor from the host (docs/docker.md)
    networks: [formation]
    healthcheck:                  # the loopback-only anonymous $SYS listener
      test: ["CMD", "mosquitto_sub", "-h", "127.0.0.1", "-p", "1884",
             "-t", "$$SYS/broker/version", "-C", "1", "-W", "3"]
      interval: 5s
      timeout: 5s
      retries: 10
      start_period: 5s
    restart: unless-stopped

  service:
    <<: *formation-image
    build:                        # the one image of fleet, linkemu and service
      context: ..
      dockerfile: docker/Dockerfile
    command: ["gcs", "serve",
              "--mission", "/missions/paper-section4.yaml",
              "--resume",                 # a restarted container carries on the persisted mission
              "--base-port", "14640",
              "--run-dir", "/runs/paper-section4",
              "--speed", "${SPEED:-1}",
              "--duration", "${DURATION:-150}",
              "--connect-timeout", "120",
              "--mqtt", "mqtt://mosquitto:1883", "--fleet", "demo",
              "--mqtt-username", "daemon",
              "--mqtt-password-file", "/run/secrets/mqtt-daemon.password"]
    volumes:
      - type: bind
        source: ../missions/paper-section4.yaml
        target: /missions/paper-section4.yaml
        read_only: true
      - type: bind
        source: ./mqtt/daemon.password
        target: /run/secrets/mqtt-daemon.password
        read_only: true
      - type: volume
        source: runs
        target: /runs
    depends_on:
      mosquitto:
        condition: service_healthy
    healthcheck:                  # listening on every vehicle link
      test: ["CMD", "python", "/opt/formation/udp_bound.py", "14640", "6"]
      interval: 2s
      timeout: 5s
      retries: 15
      start_period: 10s
    restart: "no"                 # flies DURATION once, writes /runs/paper-section4/, exits 0

  linkemu:
    <<: *formation-image
    command: ["protocol.linkemu",
              "--config", "/etc/formation/linkemu.yaml",
              "--speed", "${SPEED:-1}",
              "--stats-interval", "30",
              "--json", "/runs/linkemu-stats.json"]
    volumes:
      - type: bind
        source: ./linkemu.yaml
        target: /etc/formation/linkemu.yaml
        read_only: true
      - type: volume
        source: runs
        target: /runs
    depends_on:
      service:                    # `service` must resolve when the emulator starts;
        condition: service_healthy  # restart with it so the name is resolved again
        restart: true
    healthcheck:                  # bound the six vehicle-side ports
      test: ["CMD", "python", "/opt/formation/udp_bound.py", "14540", "6"]
      interval: 2s
      timeout: 5s
      retries: 15
      start_period: 10s
    restart: unless-stopped

  fleet:
    <<: *formation-image
    command: ["vehicle_sim",
              "--mission", "/missions/paper-section4.yaml",
              "--profile", "fixed-wing",
              "--count", "6",
              "--target", "linkemu:14540",
              "--speed", "${SPEED:-1}"]
    volumes:
      - type: bind
        source: ../missions/paper-section4.yaml
        target: /missions/paper-section4.yaml
        read_only: true
    depends_on:
      linkemu:
        condition: service_healthy
        restart: true
    restart: unless-stopped

networks:
  formation:
    driver: bridge

volumes:
  runs:                           # formation_runs: summary.json, flight.tlog, figure3.png, ...
