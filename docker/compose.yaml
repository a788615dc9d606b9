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
#
# Profile `agents` (docs/agents.md, docs/scaling.md): the paper's protocol distributed, one
# `gcs agent` per vehicle, the fleet split across two bridged Mosquitto brokers:
#
#   agents-fleet (6 SITL) ─MAVLink/UDP on its loopback─ agent-1..3 ─MQTT─ broker-a
#                                                      agent-4..6 ─MQTT─ broker-b ═bridge═ broker-a
#   agents-start: the retained start message (mission time 0 ten seconds ahead)
#
#   docker compose -f docker/compose.yaml --profile agents up --build \
#       agents-fleet agent-1 agent-2 agent-3 agent-4 agent-5 agent-6 agents-start
#
# (`--profile agents up` alone also starts the central stack above, which is independent.)
# Each agent shares the fleet container's network namespace (network_mode: service:...),
# as a companion computer sits next to its autopilot: vehicle k is on 127.0.0.1:14540+k-1.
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

  # -- profile `agents` ---------------------------------------------------------------
  broker-a:
    image: eclipse-mosquitto:2
    profiles: [agents]
    volumes:
      - type: bind
        source: ./agents/broker-a.conf
        target: /mosquitto/config/mosquitto.conf
        read_only: true
    networks: [agents]
    healthcheck: &broker-health
      test: ["CMD", "mosquitto_sub", "-h", "127.0.0.1", "-p", "1883",
             "-t", "$$SYS/broker/version", "-C", "1", "-W", "3"]
      interval: 5s
      timeout: 5s
      retries: 10
      start_period: 5s
    restart: unless-stopped

  broker-b:
    image: eclipse-mosquitto:2
    profiles: [agents]
    volumes:
      - type: bind
        source: ./agents/broker-b.conf
        target: /mosquitto/config/mosquitto.conf
        read_only: true
    networks: [agents]
    healthcheck: *broker-health
    depends_on:
      broker-a:
        condition: service_healthy
    restart: unless-stopped

  agents-fleet:
    <<: *formation-image
    profiles: [agents]
    networks: [agents]
    command: ["vehicle_sim",
              "--mission", "/missions/paper-section4.yaml",
              "--target", "127.0.0.1:14540",
              "--speed", "${SPEED:-1}"]
    volumes: &agents-mission
      - type: bind
        source: ../missions/paper-section4.yaml
        target: /missions/paper-section4.yaml
        read_only: true
    restart: unless-stopped

  agent-1: &agent
    image: formation-consensus:local  # the project's image, without the anchor's networks:
    init: true                        # a shared namespace (network_mode) excludes them
    profiles: [agents]
    network_mode: "service:agents-fleet"
    command: ["gcs", "agent", "--mission", "/missions/paper-section4.yaml", "--vehicle", "1",
              "--mavlink", "udpin://127.0.0.1:14540", "--mqtt", "mqtt://broker-a:1883",
              "--fleet", "agents", "--speed", "${SPEED:-1}", "--forever"]
    volumes: *agents-mission
    depends_on:
      agents-fleet:
        condition: service_started
      broker-a:
        condition: service_healthy
      broker-b:
        condition: service_healthy
    restart: unless-stopped

  agent-2:
    <<: *agent
    command: ["gcs", "agent", "--mission", "/missions/paper-section4.yaml", "--vehicle", "2",
              "--mavlink", "udpin://127.0.0.1:14541", "--mqtt", "mqtt://broker-a:1883",
              "--fleet", "agents", "--speed", "${SPEED:-1}", "--forever"]

  agent-3:
    <<: *agent
    command: ["gcs", "agent", "--mission", "/missions/paper-section4.yaml", "--vehicle", "3",
              "--mavlink", "udpin://127.0.0.1:14542", "--mqtt", "mqtt://broker-a:1883",
              "--fleet", "agents", "--speed", "${SPEED:-1}", "--forever"]

  agent-4:
    <<: *agent
    command: ["gcs", "agent", "--mission", "/missions/paper-section4.yaml", "--vehicle", "4",
              "--mavlink", "udpin://127.0.0.1:14543", "--mqtt", "mqtt://broker-b:1883",
              "--fleet", "agents", "--speed", "${SPEED:-1}", "--forever"]

  agent-5:
    <<: *agent
    command: ["gcs", "agent", "--mission", "/missions/paper-section4.yaml", "--vehicle", "5",
              "--mavlink", "udpin://127.0.0.1:14544", "--mqtt", "mqtt://broker-b:1883",
              "--fleet", "agents", "--speed", "${SPEED:-1}", "--forever"]

  agent-6:
    <<: *agent
    command: ["gcs", "agent", "--mission", "/missions/paper-section4.yaml", "--vehicle", "6",
              "--mavlink", "udpin://127.0.0.1:14545", "--mqtt", "mqtt://broker-b:1883",
              "--fleet", "agents", "--speed", "${SPEED:-1}", "--forever"]

  agents-start:                   # what `gcs serve --agents` does for a supervised fleet
    <<: *formation-image
    profiles: [agents]
    networks: [agents]
    command: ["gcs.agent.start", "--mission", "/missions/paper-section4.yaml",
              "--mqtt", "mqtt://broker-a:1883", "--fleet", "agents",
              "--in", "10", "--speed", "${SPEED:-1}"]
    volumes: *agents-mission
    depends_on:
      broker-a:
        condition: service_healthy
    restart: "no"

networks:
  formation:
    driver: bridge
  agents:                         # profile `agents`
    driver: bridge

volumes:
  runs:                           # formation_runs: summary.json, flight.tlog, figure3.png, ...
