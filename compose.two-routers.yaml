# Across gateways: a router per gateway machine, connected router to router (Zenoh routes
# between them itself; no relay of cofuse's). The first router (compose.yaml's `zenoh`) serves
# ingest, attitude and calibrate; the second serves the fusers and the viewer, and any consumer
# of the positions. Two fusers share the formations by rendezvous hashing over their liveliness
# tokens (docs/scaling.md): stop one and the other continues its formations from their last
# estimates, kept by both routers' memory storage.
#
#   docker compose -f compose.yaml -f compose.two-routers.yaml up --build
#
# Here both routers run on one machine; on two, run `zenoh-fusers` beside the fusers and point
# configs/zenoh/router-fusers.json5's `connect` at the first machine (behind TLS and access
# control: configs/secure/).

services:
  zenoh-fusers:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    depends_on: [zenoh]
    command: ["-c", "/etc/zenoh/router-fusers.json5"]
    volumes:
      - ./configs/zenoh:/etc/zenoh:ro
    ports:
      - "127.0.0.1:7448:7448"

  fuse:
    depends_on: [zenoh-fusers]
    command: ["fuse", "--site-config", "/etc/cofuse/site.toml", "--instance", "fuser-a",
              "--connect", "tcp/zenoh-fusers:7448"]

  fuse-b:
    build: .
    image: cofuse:0.1.0
    restart: unless-stopped
    depends_on: [zenoh-fusers]
    volumes:
      - ./configs:/etc/cofuse:ro
    command: ["fuse", "--site-config", "/etc/cofuse/site.toml", "--instance", "fuser-b",
              "--connect", "tcp/zenoh-fusers:7448"]

  viz:
    depends_on: [zenoh-fusers]
    command: ["viz", "--save", "/data/cofuse.rrd", "--site-config", "/etc/cofuse/site.toml",
              "--connect", "tcp/zenoh-fusers:7448"]
