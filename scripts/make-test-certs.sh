#!/bin/sh
# make-test-certs.sh: a test CA and the mutual-TLS certificates of a flightd fleet (openssl).
#
# Usage: scripts/make-test-certs.sh OUTDIR [NAME ...]
#
#   NAME defaults to: router ground mocap uav1 uav2 uav3 uav4
#   Each certificate's subject common name (CN) is NAME; the router's Zenoh access control matches
#   on it, so a vehicle's NAME must be uav<vehicle id> (uav1 for vehicle.id 1), the ground station
#   is "ground" and the motion-capture host "mocap".
#
# Layout written (nothing is written into the repository unless you point OUTDIR there):
#   OUTDIR/ca/ca.pem, OUTDIR/ca/ca-key.pem   the CA; keep ca-key.pem off the vehicles
#   OUTDIR/NAME/ca.pem cert.pem key.pem      copy this directory to host NAME as /etc/flightd/tls
#
# Re-running with an OUTDIR that already holds a CA signs the new NAMEs with that CA (to add a
# vehicle); an existing NAME directory is left alone. ROUTER_SAN adds subject alternative names to
# the router's certificate (clients verify the address they connect to against them), e.g.
#   ROUTER_SAN="DNS:zenoh-router.fleet,IP:198.18.0.1" scripts/make-test-certs.sh /tmp/fleet-tls
# The router always gets DNS:localhost and IP:127.0.0.1. Keys: EC P-256, PKCS#8, mode 0600.
# DAYS (default 365) sets the validity. These are test certificates: for a real fleet, use your
# organisation's CA and keep the CA key offline.
set -eu

if [ $# -lt 1 ] || [ "$1" = "-h" ] || [ "$1" = "--help" ]; then
    sed -n '2,21p' "$0" | sed 's/^# \{0,1\}//'
    [ $# -ge 1 ] && exit 0
    exit 2
fi
command -v openssl >/dev/null 2>&1 || { echo "make-test-certs.sh: openssl not found" >&2; exit 1; }

out=$1
shift
[ $# -gt 0 ] || set -- router ground mocap uav1 uav2 uav3 uav4
days=${DAYS:-365}
umask 077

for name in "$@"; do
    case $name in
        ca|*[!A-Za-z0-9_.-]*|'') echo "make-test-certs.sh: bad name '$name' (letters, digits, _ . -; not 'ca')" >&2; exit 2 ;;
    esac
done

mkdir -p "$out/ca"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT INT TERM

if [ ! -f "$out/ca/ca.pem" ]; then
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/ca/ca-key.pem" 2>/dev/null
    cat >"$tmp/ca.ext" <<EXT
basicConstraints = critical, CA:TRUE, pathlen:0
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
EXT
    openssl req -new -key "$out/ca/ca-key.pem" -subj "/O=flightd test/CN=flightd test CA" -out "$tmp/ca.csr"
    openssl x509 -req -in "$tmp/ca.csr" -signkey "$out/ca/ca-key.pem" -days "$days" -sha256 \
        -extfile "$tmp/ca.ext" -out "$out/ca/ca.pem" 2>/dev/null
    chmod 644 "$out/ca/ca.pem"
    echo "CA: $out/ca/ca.pem"
fi

for name in "$@"; do
    dir=$out/$name
    if [ -f "$dir/cert.pem" ]; then
        echo "$name: exists, left alone ($dir)"
        continue
    fi
    mkdir -p "$dir"
    san="DNS:$name"
    [ "$name" = router ] && san="$san,DNS:localhost,IP:127.0.0.1${ROUTER_SAN:+,$ROUTER_SAN}"
    cat >"$tmp/$name.ext" <<EXT
basicConstraints = critical, CA:FALSE
keyUsage = critical, digitalSignature
extendedKeyUsage = serverAuth, clientAuth
subjectAltName = $san
authorityKeyIdentifier = keyid
subjectKeyIdentifier = hash
EXT
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$dir/key.pem" 2>/dev/null
    openssl req -new -key "$dir/key.pem" -subj "/O=flightd test/CN=$name" -out "$tmp/$name.csr"
    openssl x509 -req -in "$tmp/$name.csr" -CA "$out/ca/ca.pem" -CAkey "$out/ca/ca-key.pem" \
        -CAcreateserial -CAserial "$tmp/ca.srl" -days "$days" -sha256 -extfile "$tmp/$name.ext" \
        -out "$dir/cert.pem" 2>/dev/null
    cp "$out/ca/ca.pem" "$dir/ca.pem"
    chmod 644 "$dir/cert.pem" "$dir/ca.pem"
    echo "$name: $dir (CN=$name, $san)"
done
