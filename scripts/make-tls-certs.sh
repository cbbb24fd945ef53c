#!/usr/bin/env bash
# Make a throw-away TLS PKI for the zenoh links (configs/zenoh/*-tls.json5, router-acl.json5).
#
#   scripts/make-tls-certs.sh OUT_DIR [CLIENT_NAME ...]
#
# Writes into OUT_DIR (created, mode 0700):
#   ca.pem / ca.key          a self-signed CA (EC P-256, 10 years); ca.key stays with the operator
#   router.pem / router.key  the routers' server certificate, SANs: localhost, 127.0.0.1, ::1,
#                            router, router-a, router-b (the docker-compose service names) and
#                            any names in $ROUTER_SANS (space-separated DNS names or IPs)
#   NAME.pem / NAME.key      one client certificate per CLIENT_NAME (default: "client"), CN=NAME,
#                            for mutual TLS; the router's ACL matches a client by this CN
#                            (cert_common_names), so give each node its node id, e.g. base
#
# Needs the openssl command line (OpenSSL 1.1.1 or 3.x). Private keys are PKCS#8 PEM, mode 0600.
# Certificates are for development and tests: nothing here is fit for production key management.
set -euo pipefail

if [ $# -lt 1 ] || [ "${1:-}" = "-h" ] || [ "${1:-}" = "--help" ]; then
  sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//'
  exit 2
fi
command -v openssl >/dev/null 2>&1 || { echo "make-tls-certs: openssl not found (apt-get install openssl)" >&2; exit 1; }

out=$1
shift
clients=("$@")
[ ${#clients[@]} -gt 0 ] || clients=(client)
for name in "${clients[@]}"; do
  case "$name" in
    ''|*[!A-Za-z0-9_.-]*) echo "make-tls-certs: bad client name '$name' (use [A-Za-z0-9_.-])" >&2; exit 2 ;;
    ca|router) echo "make-tls-certs: '$name' is reserved" >&2; exit 2 ;;
  esac
done

umask 077
mkdir -p "$out"
chmod 700 "$out"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
days=3650

newkey() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

# --- CA
newkey "$out/ca.key"
cat >"$tmp/ca.ext" <<EXT
basicConstraints=critical,CA:TRUE,pathlen:0
keyUsage=critical,keyCertSign,cRLSign
subjectKeyIdentifier=hash
EXT
openssl req -new -key "$out/ca.key" -subj "/CN=mpccsas dev CA" -out "$tmp/ca.csr"
openssl x509 -req -in "$tmp/ca.csr" -signkey "$out/ca.key" -days "$days" -sha256 \
  -extfile "$tmp/ca.ext" -out "$out/ca.pem" 2>/dev/null

# sign KEY CN EXTFILE OUT_PEM
sign() {
  openssl req -new -key "$1" -subj "/CN=$2" -out "$tmp/$2.csr"
  openssl x509 -req -in "$tmp/$2.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial \
    -CAserial "$tmp/ca.srl" -days "$days" -sha256 -extfile "$3" -out "$4" 2>/dev/null
}

# --- router (server) certificate
sans="DNS:localhost,IP:127.0.0.1,IP:::1,DNS:router,DNS:router-a,DNS:router-b"
for extra in ${ROUTER_SANS:-}; do
  if [[ "$extra" =~ ^[0-9.]+$ || "$extra" == *:* ]]; then sans="$sans,IP:$extra"; else sans="$sans,DNS:$extra"; fi
done
newkey "$out/router.key"
cat >"$tmp/router.ext" <<EXT
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$sans
EXT
sign "$out/router.key" router "$tmp/router.ext" "$out/router.pem"

# --- client certificates (mutual TLS); CN = node id
for name in "${clients[@]}"; do
  newkey "$out/$name.key"
  cat >"$tmp/$name.ext" <<EXT
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth
subjectAltName=DNS:$name
EXT
  sign "$out/$name.key" "$name" "$tmp/$name.ext" "$out/$name.pem"
done

chmod 600 "$out"/*.key
chmod 644 "$out"/*.pem
for name in router "${clients[@]}"; do
  openssl verify -CAfile "$out/ca.pem" "$out/$name.pem" >/dev/null
done
echo "make-tls-certs: wrote $out: ca.pem, router.pem, ${clients[*]/%/.pem}"
