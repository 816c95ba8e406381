# cofuse on one gateway PC: the official Zenoh router and one container per service.
#
#   docker compose up --build        (the image is built from ./Dockerfile)
#
# Edit configs/site.toml for the building (reference nodes, mobile nodes, formations, gateways)
# and point the device variables at the coordinator's and the IMUs' stable serial names:
#
#   COFUSE_COORDINATOR=/dev/serial/by-id/usb-Texas_Instruments_CC2652R1_LAUNCHXL-if00
#   COFUSE_IMU_MN1A=/dev/serial/by-id/usb-1a86_USB_Serial-if00-port0 ...
#
# Inside the compose network every service reaches the router as tcp/zenoh:7447; the router is
# published on the host's loopback only (127.0.0.1:7447), where `cofuse viz`, a fuser on the host
# or examples/consumer.py can join it. For services on other PCs of the building (an ingest
# beside each coordinator), lock the router down first (TLS, a login per role, access control:
# configs/secure/compose.secure.yaml and its README), then publish the port on the LAN.

x-cofuse: &cofuse
  build: .
  image: cofuse:0.1.0
  restart: unless-stopped
  depends_on: [zenoh]
  volumes:
    - ./configs:/etc/cofuse:ro

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    # A memory storage keeps the newest estimate of every formation, so that a fuser taking a
    # formation over (another one left, or it restarted) continues its track.
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./configs/zenoh:/etc/zenoh:ro
    ports:
      - "127.0.0.1:7447:7447"

  # Across gateways, a router per gateway machine: compose.two-routers.yaml.

  ingest:
    <<: *cofuse
    command: ["ingest", "--gateway", "gw0", "--port", "/dev/cofuse-coordinator",
              "--site-config", "/etc/cofuse/site.toml", "--connect", "tcp/zenoh:7447"]
    devices:
      - "${COFUSE_COORDINATOR:-/dev/serial/by-id/usb-Texas_Instruments_CC2652R1_LAUNCHXL-if00}:/dev/cofuse-coordinator"

  attitude-mn1a:
    <<: *cofuse
    command: ["attitude", "--node", "mn1a", "--port", "/dev/cofuse-imu", "--format", "wt901",
              "--site-config", "/etc/cofuse/site.toml", "--connect", "tcp/zenoh:7447"]
    devices:
      - "${COFUSE_IMU_MN1A:-/dev/ttyUSB1}:/dev/cofuse-imu"

  attitude-mn1b:
    <<: *cofuse
    command: ["attitude", "--node", "mn1b", "--port", "/dev/cofuse-imu", "--format", "wt901",
              "--site-config", "/etc/cofuse/site.toml", "--connect", "tcp/zenoh:7447"]
    devices:
      - "${COFUSE_IMU_MN1B:-/dev/ttyUSB2}:/dev/cofuse-imu"

  calibrate:
    <<: *cofuse
    command: ["calibrate", "--state", "/var/lib/cofuse/calibration.json",
              "--site-config", "/etc/cofuse/site.toml", "--connect", "tcp/zenoh:7447"]
    volumes:
      - ./configs:/etc/cofuse:ro
      - cofuse-state:/var/lib/cofuse

  fuse:
    <<: *cofuse
    command: ["fuse", "--site-config", "/etc/cofuse/site.toml", "--connect", "tcp/zenoh:7447"]

  viz:
    <<: *cofuse
    command: ["viz", "--save", "/data/cofuse.rrd",
              "--site-config", "/etc/cofuse/site.toml", "--connect", "tcp/zenoh:7447"]
    volumes:
      - ./configs:/etc/cofuse:ro
      - ./out:/data

volumes:
  cofuse-state:
