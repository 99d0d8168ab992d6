# navreg on a navigation cart.
#
#   docker compose --profile sim up -d        # simulated Vicra (vicra-sim) + both services
#   docker compose --profile hardware up -d   # a real Polaris Vicra on /dev/ttyUSB0 + both services (cart configs)
#
# Inside the compose network every service binds 0.0.0.0; the OpenIGTLink ports 18944 (tracker-server)
# and 18945 (registration-service) are published on the host for 3D Slicer.
#
# The simulator's pty would live inside its own container, so in compose vicra-sim serves the NDI
# Combined API over TCP (`--tcp 0.0.0.0:8765`, the way a Polaris Vega does) and tracker-server reaches it
# with `--device socket://vicra-sim:8765`. The hardware variant opens the serial port instead.
#
# navdemo and tests/integration run exactly these `command:` lists as local processes (see
# navdemo/compose.py for the rewriting of host names and ports), so a wrong option here fails the tests.

name: navreg

x-navreg: &navreg
  build: .
  image: navreg:latest
  restart: unless-stopped
  environment:
    PYTHONUNBUFFERED: "1"
  init: true
  stop_grace_period: 10s

services:
  vicra-sim:
    <<: *navreg
    profiles: [sim]
    command:
      - vicra-sim
      - --tcp
      - 0.0.0.0:8765
      - --control
      - 0.0.0.0:8766
      - --seed
      - "1"
    expose:
      - "8765"
    ports:
      # control interface (place_tip, hide, ground_truth, ...), host loopback only
      - "127.0.0.1:8766:8766"
    healthcheck:
      test: ["CMD", "python", "-m", "navdemo.healthcheck", "127.0.0.1:8766"]
      interval: 5s
      timeout: 3s
      retries: 5
      start_period: 5s

  tracker-server:
    <<: *navreg
    profiles: [sim]
    command:
      - tracker-server
      - --config
      - configs/sim.yaml
      - --device
      - socket://vicra-sim:8765
      - --host
      - 0.0.0.0
      - --port
      - "18944"
    ports:
      - "18944:18944"
    depends_on:
      vicra-sim:
        condition: service_healthy
    healthcheck: &igtl-health-18944
      test: ["CMD", "python", "-m", "navdemo.healthcheck", "127.0.0.1:18944"]
      interval: 5s
      timeout: 3s
      retries: 5
      start_period: 10s

  # The same service on a real Polaris Vicra over USB serial. It answers to the name tracker-server on
  # the compose network, so registration-service reaches either variant at tracker-server:18944.
  tracker-server-hw:
    <<: *navreg
    profiles: [hardware]
    command:
      - tracker-server
      - --config
      - configs/vicra.yaml
      - --device
      - serial:///dev/ttyUSB0?baud=115200
      - --host
      - 0.0.0.0
      - --port
      - "18944"
    devices:
      - "/dev/ttyUSB0:/dev/ttyUSB0"
    volumes:
      # your tools' NDI .rom files (configs/roms/ndi/README.md), read without rebuilding the image
      - ./configs/roms/ndi:/app/configs/roms/ndi:ro
    group_add:
      - dialout
    ports:
      - "18944:18944"
    networks:
      default:
        aliases:
          - tracker-server
    healthcheck: *igtl-health-18944

  registration-service: &registration
    <<: *navreg
    profiles: [sim]
    command:
      - registration-service
      - --config
      - configs/registration.yaml
      - --tracker
      - tracker-server:18944
      - --host
      - 0.0.0.0
      - --port
      - "18945"
      - --session-dir
      - /var/lib/navreg/sessions
    ports:
      - "18945:18945"
    volumes:
      - sessions:/var/lib/navreg/sessions
    healthcheck:
      test: ["CMD", "python", "-m", "navdemo.healthcheck", "127.0.0.1:18945"]
      interval: 5s
      timeout: 3s
      retries: 5
      start_period: 15s

  # The same service on a cart: configs/registration-cart.yaml carries no simulator tip, so collection
  # waits for a pivot calibration (or the stylus's own tip offset in that file).
  registration-service-hw:
    <<: *registration
    profiles: [hardware]
    command:
      - registration-service
      - --config
      - configs/registration-cart.yaml
      - --tracker
      - tracker-server:18944
      - --host
      - 0.0.0.0
      - --port
      - "18945"
      - --session-dir
      - /var/lib/navreg/sessions

volumes:
  sessions:
