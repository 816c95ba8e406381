# compose.yaml locked down (docs/security.md): the router listens on TLS only, every service
# logs in with its role's user and password, and an access-control list lets each role do only
# its own work. Generate the files first, into ./secrets (never commit them; .gitignore has it):
#
#   cofuse certs --out secrets --listen 'tls/[::]:7447' --connect tls/zenoh:7447 \
#       --host ROUTER.LAN.NAME --installed-at /etc/cofuse-secure
#   sudo chown -R "$(docker run --rm --entrypoint id cofuse:0.1.0 -u)" secrets
#   docker compose -f compose.yaml -f configs/secure/compose.secure.yaml up --build
#
# (the chown lets the image's user `cofuse` read its 0600 config; build the image first). Each
# service replaces its `--connect tcp/zenoh:7447` with `--config` of its role's file; paths here
# are relative to the project folder, as in compose.yaml. To let services on other PCs in, publish
# the router on the LAN ("7447:7447") and give each of them its role's file from ./secrets, with
# --connect tls/ROUTER.LAN.NAME:7447 (that name must be a --host of `cofuse certs`).

x-secrets: &secrets ./secrets:/etc/cofuse-secure:ro

services:
  zenoh:
    command: ["-c", "/etc/cofuse-secure/zenoh/router.json5"]
    volumes: [*secrets]

  ingest:
    command: ["ingest", "--gateway", "gw0", "--port", "/dev/cofuse-coordinator",
              "--site-config", "/etc/cofuse/site.toml",
              "--config", "/etc/cofuse-secure/zenoh/gateway.json5"]
    volumes: [*secrets]

  attitude-mn1a:
    command: ["attitude", "--node", "mn1a", "--port", "/dev/cofuse-imu", "--format", "wt901",
              "--site-config", "/etc/cofuse/site.toml",
              "--config", "/etc/cofuse-secure/zenoh/attitude.json5"]
    volumes: [*secrets]

  attitude-mn1b:
    command: ["attitude", "--node", "mn1b", "--port", "/dev/cofuse-imu", "--format", "wt901",
              "--site-config", "/etc/cofuse/site.toml",
              "--config", "/etc/cofuse-secure/zenoh/attitude.json5"]
    volumes: [*secrets]

  calibrate:
    command: ["calibrate", "--state", "/var/lib/cofuse/calibration.json",
              "--site-config", "/etc/cofuse/site.toml",
              "--config", "/etc/cofuse-secure/zenoh/calibrate.json5"]
    volumes: [*secrets]

  fuse:
    command: ["fuse", "--site-config", "/etc/cofuse/site.toml",
              "--config", "/etc/cofuse-secure/zenoh/fuser.json5"]
    volumes: [*secrets]

  viz:
    command: ["viz", "--save", "/data/cofuse.rrd", "--site-config", "/etc/cofuse/site.toml",
              "--config", "/etc/cofuse-secure/zenoh/viz.json5"]
    volumes: [*secrets]
