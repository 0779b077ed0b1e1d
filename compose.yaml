# The deployment: a pinned Zenoh router; the services join it as they are added to services/.
# Every service is configured only through environment variables (ZENOH_*, HGCR_*).
name: hgcr

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "7447:7447"
