#!/usr/bin/env bash
# docker/make-certs.sh DIR [NAME...]: a private CA, a server certificate and
# a client certificate signed by it, and a token file, for a freepush
# server with TLS, client certificates and tokens (see docker/README.md).
#
#   DIR/ca.pem, DIR/ca.key          the CA (keep ca.key offline)
#   DIR/server.pem, DIR/server.key  the server's certificate, valid for
#                                   localhost, 127.0.0.1 and each NAME (DNS
#                                   names or IP addresses the robots dial)
#   DIR/client.pem, DIR/client.key  one client certificate (CN "robot")
#   DIR/tokens                      the server's --auth-token-file: one
#                                   random token, named "robot"
#   DIR/client-token                that token alone, for the client's
#                                   --token-file
#
# Existing files in DIR are kept: run it again with a new DIR to rotate.
# Needs openssl (1.1.1 or later). Certificates are valid for 825 days.
set -euo pipefail

if [[ $# -lt 1 ]]; then
    echo "usage: $0 DIR [NAME...]" >&2
    exit 2
fi
dir=$1
shift
days=825
mkdir -p "$dir"
cd "$dir"
umask 077

san="DNS:localhost,IP:127.0.0.1"
for name in "$@"; do
    if [[ $name =~ ^[0-9.]+$ || $name == *:* ]]; then
        san+=",IP:$name"
    else
        san+=",DNS:$name"
    fi
done

if [[ ! -e ca.pem ]]; then
    openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes \
        -keyout ca.key -out ca.pem -days "$days" -subj "/CN=freepush CA" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
fi

# leaf NAME SUBJECT EXTENSIONS: NAME.key and NAME.pem signed by the CA.
leaf() {
    local name=$1 subject=$2 ext=$3
    [[ -e $name.pem ]] && return 0
    openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes \
        -keyout "$name.key" -out "$name.csr" -subj "$subject" 2>/dev/null
    printf '%s\n' "$ext" >"$name.ext"
    openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca.key -CAcreateserial \
        -days "$days" -out "$name.pem" -extfile "$name.ext" 2>/dev/null
    rm -f "$name.csr" "$name.ext"
}

leaf server "/CN=freepush server" \
    "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth
subjectAltName=$san"
leaf client "/CN=robot" \
    "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth"
rm -f ca.srl

if [[ ! -e tokens ]]; then
    token=$(openssl rand -hex 32)
    printf '# freepush tokens: <token> [name], one per line; SIGHUP reloads\n%s robot\n' \
        "$token" >tokens
    printf '%s\n' "$token" >client-token
fi
# The server in the container runs as another user: the certificates are
# public, the keys and tokens readable by the group only where you mount them.
chmod 644 ca.pem server.pem client.pem
echo "made in $dir: ca.pem server.pem server.key client.pem client.key tokens client-token"
