#!/usr/bin/env sh
# Make a private certificate authority and a TLS certificate for a Zenoh router (or for a
# simulator that listens itself), with the openssl command line tool.
#
#   deploy/zenoh/make-certs.sh OUTDIR [NAME ...]
#
# NAME: the host names and IP addresses clients will use to reach the router (each becomes a
# subjectAltName; clients check it). Default: router localhost 127.0.0.1.
# Writes OUTDIR/ca.pem (give it to every client: root_ca_certificate), OUTDIR/router.pem and
# OUTDIR/router.key (the router's listen_certificate / listen_private_key; keep the key
# secret). The CA key, OUTDIR/ca.key, signs more certificates later; keep it offline.
set -eu

if [ $# -lt 1 ]; then
    echo "usage: $0 OUTDIR [NAME ...]   (e.g. $0 deploy/zenoh/certs router localhost 127.0.0.1)" >&2
    exit 2
fi
command -v openssl >/dev/null 2>&1 || {
    echo "$0: the openssl command is needed (Debian/Ubuntu: apt-get install openssl)" >&2
    exit 2
}
out=$1
shift
[ $# -gt 0 ] || set -- router localhost 127.0.0.1
days=${CERT_DAYS:-825}

san=""
for name in "$@"; do
    case $name in
        *[!0-9.]*) entry="DNS:$name" ;;  # anything but digits and dots is a host name
        *) entry="IP:$name" ;;
    esac
    san="${san:+$san,}$entry"
done

mkdir -p "$out"
umask 077
openssl req -x509 -newkey rsa:2048 -nodes -sha256 -days "$days" \
    -subj "/CN=covrl private CA" -keyout "$out/ca.key" -out "$out/ca.pem" 2>/dev/null
openssl req -newkey rsa:2048 -nodes -sha256 \
    -subj "/CN=$1" -keyout "$out/router.key" -out "$out/router.csr" 2>/dev/null
printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n' \
    "$san" >"$out/router.ext"
openssl x509 -req -sha256 -days "$days" -in "$out/router.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
    -CAcreateserial -out "$out/router.pem" -extfile "$out/router.ext" 2>/dev/null
rm -f "$out/router.csr" "$out/router.ext" "$out/ca.srl"
chmod 644 "$out/ca.pem" "$out/router.pem"
echo "wrote $out/ca.pem, $out/router.pem, $out/router.key (names: $san)"
