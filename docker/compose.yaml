# RoPotter console on the simulated cell:
#   ROPOTTER_TOKEN=change-me docker compose -f docker/compose.yaml up
# ... driving franky-sim's FR3 instead (the "franky" profile starts the simulator too):
#   ROPOTTER_TOKEN=change-me ROPOTTER_ROBOT=franky docker compose -f docker/compose.yaml --profile franky up
# Open http://localhost:8000/?token=change-me (the viser 3D view on 8080 is embedded in that page).
#
# Host networking (Linux): franky-sim binds a loopback address and libfranka also talks UDP, so both
# containers share the host's network; the console binds 0.0.0.0, which makes the token mandatory.
name: ropotter

services:
  console:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        TORCH_VERSION: "2.13.0"
        TORCH_INDEX_URL: https://download.pytorch.org/whl/cpu
    image: ropotter:latest
    network_mode: host
    command:
      - ropotter
      - console
      - --host=0.0.0.0
      - --port=8000
      - --viser-port=8080
      - --token=${ROPOTTER_TOKEN:?set ROPOTTER_TOKEN to protect the API}
      - --robot=${ROPOTTER_ROBOT:-sim}
      - --robot-host=127.0.0.2
      - --sessions=/data/sessions
      - --checkpoints=/data/checkpoints
    volumes:
      - ropotter-data:/data
    depends_on:
      franky-sim:
        condition: service_started
        required: false   # only with --profile franky
    restart: unless-stopped

  franky-sim:
    image: ropotter:latest
    profiles: ["franky"]
    network_mode: host
    command: ["franky-sim", "--simulator", "mujoco", "--hostname", "127.0.0.2"]
    restart: unless-stopped

volumes:
  ropotter-data:
