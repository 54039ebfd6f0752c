#!/usr/bin/env bash
# A client certificate for mutual TLS, signed by the CA of make-certs.sh (docs/deployment.md, Mutual TLS).
#
#   docker/tls/make-client-cert.sh CA_DIR NAME
#
# Writes CA_DIR/NAME.pem and CA_DIR/NAME.key: a certificate for client authentication
# whose common name is NAME (the router's access control can match it with
# `cert_common_names`), signed with CA_DIR/ca.key.
set -euo pipefail
dir="${1:?usage: make-client-cert.sh CA_DIR NAME}"
name="${2:?usage: make-client-cert.sh CA_DIR NAME}"
cd "$dir"
[ -f ca.pem ] && [ -f ca.key ] || { echo "$dir has no ca.pem and ca.key: run make-certs.sh first" >&2; exit 2; }
openssl req -newkey rsa:2048 -nodes -sha256 -subj "/CN=$name" -keyout "$name.key" -out "$name.csr" 2>/dev/null
printf 'basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature,keyEncipherment\nextendedKeyUsage=clientAuth\n' \
  > "$name.ext"
openssl x509 -req -sha256 -days 825 -in "$name.csr" -CA ca.pem -CAkey ca.key -CAcreateserial \
  -extfile "$name.ext" -out "$name.pem" 2>/dev/null
rm -f "$name.csr" "$name.ext" ca.srl
chmod 600 "$name.key"
echo "wrote $dir/$name.pem, $name.key (CN=$name, client authentication)"
