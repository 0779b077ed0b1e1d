# What a machine without a container registry forces on compose.yaml, and nothing else:
#   podman-compose -f compose.yaml -f deploy/podman/compose.override.yaml up
# (make test-deploy). eclipse/zenoh cannot be pulled there, so the router is the project's own
# (`hgcr router`, the same one `hgcr up` embeds) from the project's image, with the image's own
# healthcheck (`hgcr ping`: a message through the router from one client session to another).
services:
  zenoh:
    image: hgcr:latest
    pull_policy: never
    entrypoint: ["hgcr"]
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    healthcheck:
      # !override (compose spec): replace compose.yaml's wget test; podman-compose appends lists otherwise
      test: !override ["CMD", "hgcr", "ping", "--connect", "tcp/127.0.0.1:7447"]
      timeout: 15s          # a Python start and two sessions: 1-3 s on a busy 2-core machine, not wget's 2 s
