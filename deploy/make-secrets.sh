#!/bin/sh
# Make the secrets of a deployed run: the router's TLS certificate and the CA that signs
# it, one Zenoh password per role (the router's users.txt and each service's <role>.cred),
# and the Ed25519 key pairs of the two signing roles: learner.key/learner.pub (weights)
# and replay.key/replay.pub (replay's replies). Compose hands each private key only to its
# role and the public keys to the others. Nothing here is committed: the default
# folder, deploy/secrets/, is ignored by git, and every file is mode 0600. The CA's key
# is deleted once the certificate is signed; run the script again for new secrets. The
# certificates expire after 365 days.
#
#   sh deploy/make-secrets.sh [FOLDER] [ROUTER_HOST]     (defaults: deploy/secrets zenohd)
#
# ROUTER_HOST is the name or IP address clients reach the router by. An existing FOLDER
# is left as it is, so a second run never replaces a secret in use; the secrets are made
# in a temporary folder and moved into place only when all of them exist.
set -eu
out=${1:-deploy/secrets}
host=${2:-zenohd}
if [ -e "$out" ]; then
    echo "$out exists; remove it to make new secrets" >&2
    exit 0
fi
command -v openssl >/dev/null || { echo "make-secrets.sh needs openssl" >&2; exit 2; }
umask 077
mkdir -p "$(dirname "$out")"
tmp=$(mktemp -d "$out.partial.XXXXXX")
trap 'rm -rf "$tmp"' EXIT
case $host in
    *[!0-9.]*) san="DNS:$host" ;;
    *) san="IP:$host" ;;
esac
openssl req -x509 -newkey rsa:2048 -nodes -days 365 -subj "/CN=gspl run CA" \
    -keyout "$tmp/ca.key" -out "$tmp/ca.pem" 2>/dev/null
openssl req -newkey rsa:2048 -nodes -subj "/CN=$host" \
    -keyout "$tmp/router.key" -out "$tmp/router.csr" 2>/dev/null
printf 'subjectAltName=%s,DNS:localhost,IP:127.0.0.1\n' "$san" > "$tmp/router.ext"
openssl x509 -req -days 365 -in "$tmp/router.csr" -CA "$tmp/ca.pem" -CAkey "$tmp/ca.key" \
    -CAcreateserial -extfile "$tmp/router.ext" -out "$tmp/router.pem" 2>/dev/null
rm -f "$tmp/ca.key" "$tmp/router.csr" "$tmp/router.ext" "$tmp/ca.srl"
: > "$tmp/users.txt"
for role in replay learner actor planner; do
    password=$(openssl rand -hex 24)
    printf '%s:%s\n' "$role" "$password" >> "$tmp/users.txt"
    printf '%s:%s\n' "$role" "$password" > "$tmp/$role.cred"
done
for role in learner replay; do
    openssl genpkey -algorithm ed25519 -out "$tmp/$role.key" 2>/dev/null
    openssl pkey -in "$tmp/$role.key" -pubout -out "$tmp/$role.pub"
done
mv "$tmp" "$out"
trap - EXIT
echo "secrets in $out: ca.pem, router.pem/.key, users.txt, <role>.cred, learner.key, learner.pub, replay.key, replay.pub" >&2
