#!/bin/sh
# The lab's Zenoh certificate authority and one certificate per identity, for mutual TLS.
#
#   deploy/zenoh-certs.sh DIR NAME [NAME...] [--san SAN,SAN...]
#
# DIR/ca.pem and DIR/ca.key are created on the first call (the CA; keep ca.key offline, on the
# machine that issues certificates, never on the vehicle). Each NAME gets DIR/NAME.pem and
# DIR/NAME.key, signed by that CA, with NAME as the certificate's common name: that CN is the
# identity the router's access control matches (deploy/zenoh-router.json5: "router",
# "natnet-relay", "bridge", "operator"). Every certificate is valid for 127.0.0.1 and localhost;
# --san adds names the router is reached by on the lab network (e.g. --san IP:192.0.2.10,
# DNS:mocap-pc.lab), which a client checks when it connects.
#
# Keys are EC P-256, files mode 0600 in a 0700 directory. Needs the openssl command (1.1.1+).
# Re-running for an existing NAME replaces its certificate and key (the CA stays).
set -eu

usage() {
    echo "usage: $0 DIR NAME [NAME...] [--san SAN,SAN...]" >&2
    exit 2
}
[ $# -ge 2 ] || usage
dir=$1
shift
san="DNS:localhost,IP:127.0.0.1"
names=""
while [ $# -gt 0 ]; do
    case $1 in
    --san)
        [ $# -ge 2 ] || usage
        san="$san,$2"
        shift 2
        ;;
    -*) usage ;;
    *)
        case $1 in
        *[!A-Za-z0-9._-]*) echo "$0: $1: a name is letters, digits, '.', '_' or '-'" >&2; exit 2 ;;
        esac
        names="$names $1"
        shift
        ;;
    esac
done
[ -n "$names" ] || usage

umask 077
mkdir -p "$dir"
chmod 700 "$dir"
days_ca=3650
days=825

if [ ! -f "$dir/ca.key" ]; then
    openssl req -x509 -new -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes \
        -keyout "$dir/ca.key" -out "$dir/ca.pem" -days "$days_ca" \
        -subj "/CN=aerograsp lab CA" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
fi

ext="$dir/.ext.$$"
trap 'rm -f "$ext" "$dir"/*.csr' EXIT
for name in $names; do
    openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes \
        -keyout "$dir/$name.key" -out "$dir/$name.csr" -subj "/CN=$name" 2>/dev/null
    printf '%s\n' \
        "basicConstraints=critical,CA:FALSE" \
        "keyUsage=critical,digitalSignature" \
        "extendedKeyUsage=serverAuth,clientAuth" \
        "subjectAltName=$san" >"$ext"
    openssl x509 -req -in "$dir/$name.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" \
        -CAcreateserial -out "$dir/$name.pem" -days "$days" -extfile "$ext" 2>/dev/null
    # rustls (inside Zenoh) reads PKCS#8 keys
    openssl pkcs8 -topk8 -nocrypt -in "$dir/$name.key" -out "$dir/$name.key.p8"
    mv "$dir/$name.key.p8" "$dir/$name.key"
    chmod 600 "$dir/$name.key" "$dir/$name.pem"
    echo "$dir/$name.pem: CN=$name, signed by $dir/ca.pem"
done
chmod 600 "$dir/ca.key"
chmod 644 "$dir/ca.pem"
