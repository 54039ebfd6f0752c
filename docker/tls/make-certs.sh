#!/usr/bin/env bash
# A private CA and the router's certificate, with openssl (see docs/deployment.md, TLS).
#
#   docker/tls/make-certs.sh OUT_DIR [NAME ...]
#
# NAMEs are the host names and IP addresses clients reach the router by (default:
# zenoh localhost 127.0.0.1). Writes OUT_DIR/ca.pem (give it to every client),
# OUT_DIR/ca.key (keep it offline), OUT_DIR/router.pem and OUT_DIR/router.key (the router's).
set -euo pipefail
out="${1:?usage: make-certs.sh OUT_DIR [NAME ...]}"
shift
names=("$@")
[ ${#names[@]} -gt 0 ] || names=(zenoh localhost 127.0.0.1)
san=""
for n in "${names[@]}"; do
  if [[ "$n" =~ ^[0-9.]+$ || "$n" == *:* ]]; then san+="IP:$n,"; else san+="DNS:$n,"; fi
done
san="${san%,}"
mkdir -p "$out"
cd "$out"
openssl req -x509 -newkey rsa:2048 -nodes -sha256 -days 825 -subj "/CN=cds_service CA" \
  -keyout ca.key -out ca.pem \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
openssl req -newkey rsa:2048 -nodes -sha256 -subj "/CN=${names[0]}" -keyout router.key -out router.csr 2>/dev/null
printf 'basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\nsubjectAltName=%s\n' \
  "$san" > router.ext
openssl x509 -req -sha256 -days 825 -in router.csr -CA ca.pem -CAkey ca.key -CAcreateserial \
  -extfile router.ext -out router.pem 2>/dev/null
rm -f router.csr router.ext ca.srl
chmod 600 ca.key router.key
echo "wrote $out/ca.pem, ca.key, router.pem, router.key (names: ${names[*]})"
