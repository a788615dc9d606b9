#!/bin/sh
# New random passwords for the compose stack's MQTT accounts (daemon, operator, monitor):
# writes docker/mqtt/<user>.password (mode 600) and docker/mosquitto.passwd (hashed).
# Needs mosquitto_passwd (apt install mosquitto-clients ... or mosquitto); run from anywhere.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
passwd="$here/../mosquitto.passwd"
umask 077
: > "$passwd"
for user in daemon operator monitor; do
    head -c 18 /dev/urandom | base64 | tr -d '/+=' > "$here/$user.password"
    mosquitto_passwd -b "$passwd" "$user" "$(cat "$here/$user.password")"
done
chmod 644 "$passwd"  # hashes only; the container's mosquitto user must read it
echo "wrote $passwd and $here/{daemon,operator,monitor}.password"
