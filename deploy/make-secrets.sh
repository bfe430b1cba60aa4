#!/bin/sh
# Make the secrets of a deployed run: a CA and the router's TLS certificate, one Zenoh
# password per role (the router's users.txt and each service's <role>.cred), and the run's
# signing secret (secret.key). Nothing here is committed: the default folder,
# deploy/secrets/, is ignored by git, and every file is mode 0600.
#
#   sh deploy/make-secrets.sh [FOLDER] [ROUTER_HOST]     (defaults: deploy/secrets zenohd)
#
# An existing folder is left as it is, so a second run never replaces a secret in use.
set -eu
out=${1:-deploy/secrets}
host=${2:-zenohd}
if [ -e "$out/users.txt" ]; then
    echo "$out already holds secrets; remove it to make new ones" >&2
    exit 0
fi
command -v openssl >/dev/null || { echo "make-secrets.sh needs openssl" >&2; exit 2; }
umask 077
mkdir -p "$out"
openssl req -x509 -newkey rsa:2048 -nodes -days 365 -subj "/CN=gspl run CA" \
    -keyout "$out/ca.key" -out "$out/ca.pem" 2>/dev/null
openssl req -newkey rsa:2048 -nodes -subj "/CN=$host" \
    -keyout "$out/router.key" -out "$out/router.csr" 2>/dev/null
printf 'subjectAltName=DNS:%s,DNS:localhost,IP:127.0.0.1\n' "$host" > "$out/router.ext"
openssl x509 -req -days 365 -in "$out/router.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
    -CAcreateserial -extfile "$out/router.ext" -out "$out/router.pem" 2>/dev/null
rm -f "$out/router.csr" "$out/router.ext" "$out/ca.srl"
: > "$out/users.txt"
for role in replay learner actor planner; do
    password=$(openssl rand -hex 24)
    printf '%s:%s\n' "$role" "$password" >> "$out/users.txt"
    printf '%s:%s\n' "$role" "$password" > "$out/$role.cred"
done
openssl rand 32 > "$out/secret.key"
echo "secrets in $out: ca.pem, router.pem/.key, users.txt, <role>.cred, secret.key" >&2
