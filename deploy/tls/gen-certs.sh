#!/bin/sh
# Example certificates for deploy/zenoh/router-tls-acl.json5 (a private CA, a router, a companion,
# a ground client). For trials only: keep the CA key offline for a real fleet.
#   sh deploy/tls/gen-certs.sh OUT_DIR [VEHICLE_ID]      (environment: DAYS, ROUTER_SAN)
set -eu
OUT=${1:-./certs}
VEH=${2:-1}
DAYS=${DAYS:-825}
mkdir -p "$OUT"
cd "$OUT"
openssl req -x509 -newkey rsa:2048 -nodes -days "$DAYS" -keyout ca.key -out ca.pem \
    -subj "/CN=powersvc-fleet-ca" >/dev/null 2>&1
leaf() {  # name common-name subjectAltName
    openssl req -newkey rsa:2048 -nodes -keyout "$1.key" -out "$1.csr" -subj "/CN=$2" >/dev/null 2>&1
    printf 'subjectAltName=%s\nextendedKeyUsage=serverAuth,clientAuth\n' "$3" > "$1.ext"
    openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days "$DAYS" \
        -extfile "$1.ext" -out "$1.pem" >/dev/null 2>&1
    rm -f "$1.csr" "$1.ext"
}
# The router's name must match what clients connect to (tls/router:7448, tls/localhost:7448);
# ROUTER_SAN replaces these names with the ground station's, e.g. ROUTER_SAN="DNS:router,IP:192.168.144.10".
ROUTER_SAN=${ROUTER_SAN:-DNS:router,DNS:localhost,IP:127.0.0.1}
leaf router powersvc-router "$ROUTER_SAN"
# Access control matches these common names (cert_common_names in the router config).
leaf companion "companion-$VEH" "DNS:companion-$VEH"
leaf gcs gcs-1 "DNS:gcs-1"
chmod 600 ./*.key
echo "certificates in $(pwd): ca.pem router.{pem,key} companion.{pem,key} (CN companion-$VEH) gcs.{pem,key}"
