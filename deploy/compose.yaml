# Ground station: a Zenoh router that the fleet's companions connect to, a listener printing
# every powersvc record, and the overlay page. From the repository root:
#   docker compose -f deploy/compose.yaml up --build
# Companions then run: powersvc run ... -m client -e tcp/<this host>:7447
services:
  router:
    build: {context: .., dockerfile: deploy/Dockerfile}
    image: powersvc:latest
    # A Python Zenoh session in router mode (docs/reference.md §9); it also prints fleet liveliness.
    command: ["listen", "-m", "router", "-c", "/etc/powersvc/zenoh/router-fleet.json5",
              "--key", "powersvc/*/alive"]
    ports: ["7447:7447/tcp"]
    restart: unless-stopped
  listen:
    image: powersvc:latest
    depends_on: [router]
    command: ["listen", "-m", "client", "-e", "tcp/router:7447", "--no-multicast-scouting",
              "--key", "powersvc/**"]
    restart: unless-stopped
  # The ground-station page (docs/overlay.md) on http://127.0.0.1:8080/ of this host: inside the container it
  # must bind 0.0.0.0 for the port mapping; the mapping publishes it on the host's loopback only.
  overlay:
    image: powersvc:latest
    depends_on: [router]
    command: ["overlay", "-m", "client", "-e", "tcp/router:7447", "--no-multicast-scouting", "--bind", "0.0.0.0"]
    ports: ["127.0.0.1:8080:8080/tcp"]
    restart: unless-stopped
  # TLS + access control variant: generate certificates first (sh deploy/tls/gen-certs.sh deploy/certs)
  # and start with: docker compose -f deploy/compose.yaml --profile tls up
  router-tls:
    profiles: [tls]
    image: powersvc:latest
    command: ["listen", "-m", "router", "-c", "/etc/powersvc/zenoh/router-tls-acl.json5",
              "--key", "powersvc/*/alive"]
    volumes: ["./certs:/etc/powersvc/certs:ro"]
    ports: ["7448:7448/tcp"]
    restart: unless-stopped
