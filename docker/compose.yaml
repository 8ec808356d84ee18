# The daemon fed over UDP by a simulator container (walking demo subject, 3 ghost markers, 240 Hz).
#   docker compose -f docker/compose.yaml up --build
#   viewer: http://127.0.0.1:8765/    health: http://127.0.0.1:8765/healthz
services:
  vststream:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: vststream:latest
    command: ["--source", "udp://0.0.0.0:9000", "--ws", "0.0.0.0:8765", "--log-format", "json",
              "--record", "/var/lib/vststream/recordings"]
    ports:
      - "127.0.0.1:8765:8765/tcp"
    volumes:
      - recordings:/var/lib/vststream
    stop_grace_period: 5s
    restart: unless-stopped
    # For a serial marker source, pass the device through and use --source serial:///dev/ttyUSB0?baud=921600:
    # devices:
    #   - /dev/ttyUSB0:/dev/ttyUSB0

  simulator:
    image: vststream:latest
    depends_on:
      - vststream
    entrypoint: ["python", "/opt/vststream/simulators/emit.py"]
    command: ["--transport", "udp", "--to", "vststream:9000", "--scenario", "walk", "--rate", "240",
              "--ghosts", "3", "--frames", "0"]
    restart: unless-stopped
    healthcheck:
      disable: true

volumes:
  recordings:
