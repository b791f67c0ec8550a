# modarm as four containers on isolated networks: `docker compose up --build`
# (or `docker-compose up --build`). Secrets come from docker/modarm.env (copy
# docker/modarm.env.example); see docs/deployment.md.
#
#   browser ──:8080──▶ upper-hmi ──hmi──▶ master-pc ──fieldbus (Modbus :502)──▶ motion-ctrl ──can (UDP broadcast)──▶ drive-sim
#                          └──────────────────sim (drive-sim control API :7300)────────────────────────────────────────┘
#
# Only the console's port is published. fieldbus, can and sim are internal:
# nothing outside the stack reaches them, and they reach nothing outside.
# Every variable below has a default; a `.env` file beside this one or the
# shell can override it (MODARM_CAN_SUBNET and MODARM_CAN_BROADCAST together).

x-modarm: &modarm
  image: modarm:${MODARM_TAG:-local}
  stop_grace_period: 10s
  logging:
    driver: json-file
    options:
      max-size: 10m
      max-file: "3"

services:
  drive-sim:
    <<: *modarm
    # The only service with a build section: compose builds the image once,
    # for the first service it starts, and the other three run the same image.
    build:
      context: ${MODARM_BUILD_CONTEXT:-.}
      dockerfile: ${MODARM_DOCKERFILE:-docker/Dockerfile}
    command: ["drive-sim"]
    environment:
      MODARM_CAN: udp-broadcast://${MODARM_CAN_BROADCAST:-172.30.0.255}:47000
      MODARM_DRIVE_SIM_HTTP: 0.0.0.0:7300
      MODARM_ASSEMBLY: ${MODARM_ASSEMBLY:-paper-6dof}
      # The drives' SYNC/RPDO watchdog, ms (the design's 20).
      MODARM_SIM_RPDO_TIMEOUT_MS: ${MODARM_SIM_RPDO_TIMEOUT_MS:-20}
      RUST_LOG: ${RUST_LOG:-info}
    networks: [can, sim]
    healthcheck:
      test: ["CMD", "/modarm", "health", "http://127.0.0.1:7300/healthz"]
      interval: 3s
      timeout: 4s
      retries: 3
      start_period: 20s
    # A crashed plant comes back with its drives disabled and braked; the arm
    # moves again only after an operator's reset and enable.
    restart: on-failure

  motion-ctrl:
    <<: *modarm
    command: ["motion-ctrl"]
    environment:
      MODARM_CAN: udp-broadcast://${MODARM_CAN_BROADCAST:-172.30.0.255}:47000
      MODARM_MODBUS_LISTEN: 0.0.0.0:502
      MODARM_MOTION_CTRL_HTTP: 0.0.0.0:7201
      # Bus cycles the master's sequence may stand still before a quick stop.
      MODARM_WATCHDOG_CYCLES: ${MODARM_WATCHDOG_CYCLES:-3}
      MODARM_ASSEMBLY: ${MODARM_ASSEMBLY:-paper-6dof}
      RUST_LOG: ${RUST_LOG:-info}
    networks: [fieldbus, can]
    depends_on:
      drive-sim:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "/modarm", "health", "http://127.0.0.1:7201/healthz"]
      interval: 3s
      timeout: 4s
      retries: 3
      start_period: 20s
    # A restarted motion controller boots the bus again and leaves every drive
    # disabled: a trip stays latched until the master resets it.
    restart: on-failure

  master-pc:
    <<: *modarm
    command: ["master-pc"]
    env_file: ${MODARM_ENV_FILE:-docker/modarm.env}
    environment:
      MODARM_MASTER_LISTEN: 0.0.0.0:7100
      MODARM_MASTER_HTTP: 0.0.0.0:7101
      MODARM_MODBUS_ADDR: motion-ctrl:502
      MODARM_ASSEMBLY: ${MODARM_ASSEMBLY:-paper-6dof}
      # motion-ctrl's watchdog; master-pc waits twice its window for an answer.
      MODARM_WATCHDOG_CYCLES: ${MODARM_WATCHDOG_CYCLES:-3}
      RUST_LOG: ${RUST_LOG:-info}
    networks: [hmi, fieldbus]
    depends_on:
      motion-ctrl:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "/modarm", "health", "http://127.0.0.1:7101/healthz"]
      interval: 3s
      timeout: 4s
      retries: 3
      start_period: 10s
    # Not restarted by Docker: a master that died mid-motion is looked at by a
    # person; motion-ctrl's watchdog has already stopped the arm.
    restart: "no"

  upper-hmi:
    <<: *modarm
    command: ["upper-hmi"]
    # MODARM_MASTER_TOKEN and MODARM_ADMIN_PASSWORD (the first administrator,
    # `admin`, created while the console has no administrator).
    env_file: ${MODARM_ENV_FILE:-docker/modarm.env}
    environment:
      MODARM_HMI_LISTEN: 0.0.0.0:8080
      MODARM_MASTER_ADDR: master-pc:7100
      # The simulator panel's proxy; the browser never reaches drive-sim itself.
      MODARM_SIM_URL: http://drive-sim:7300
      # Users, programs and the audit log (SQLite).
      MODARM_HMI_DATA: /data
      RUST_LOG: ${RUST_LOG:-info}
    # The console's users, programs and audit log (SQLite) persist in a named
    # volume; the image has /data owned by the services' user (65534), which a
    # new volume takes over. `docker compose down -v` removes it.
    volumes:
      - hmi-data:/data
    networks: [hmi, sim]
    ports:
      # Loopback only by default. The console logs operators in, but it speaks
      # plain HTTP: put TLS in front of it before serving operator stations on
      # the network (MODARM_HMI_BIND=0.0.0.0).
      - ${MODARM_HMI_BIND:-127.0.0.1}:${MODARM_HMI_PORT:-8080}:8080
    depends_on:
      master-pc:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "/modarm", "health", "http://127.0.0.1:8080/healthz"]
      interval: 3s
      timeout: 4s
      retries: 3
      start_period: 10s
    # The console only relays: a restarted one reconnects as an observer until
    # a browser logs in and connects, and commands nothing by itself.
    restart: on-failure

networks:
  # The console's link to master-pc; the only network with a way out, for the published port.
  hmi: {}
  # Modbus TCP between master-pc and motion-ctrl.
  fieldbus:
    internal: true
  # The virtual CAN bus: frames go to this subnet's broadcast address (internal
  # networks drop multicast), so the subnet is fixed.
  can:
    internal: true
    ipam:
      config:
        - subnet: ${MODARM_CAN_SUBNET:-172.30.0.0/24}
  # drive-sim's control API, for the console's simulator panel only.
  sim:
    internal: true

volumes:
  # The console's SQLite database (users, programs, audit log).
  hmi-data: {}
