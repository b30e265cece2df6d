#!/bin/sh
# Entrypoint of the vehicle-sim image. With EDGE_HOST set, resolve it once and fly against
# udpout:<its IPv4>:${EDGE_PORT:-14540}: the UDP link would otherwise resolve the name on every
# datagram it sends. Without EDGE_HOST, the arguments go to `edgempc vehicle` unchanged.
set -eu
if [ -n "${EDGE_HOST:-}" ]; then
    ip=$(getent ahostsv4 "$EDGE_HOST" | awk 'NR == 1 { print $1 }')
    if [ -z "$ip" ]; then
        echo "vehicle-entrypoint: cannot resolve EDGE_HOST=$EDGE_HOST" >&2
        exit 1
    fi
    exec edgempc vehicle --connect "udpout:$ip:${EDGE_PORT:-14540}" "$@"
fi
exec edgempc vehicle "$@"
