#!/usr/bin/env bash
# make-certs.sh: the private PKI and passwords of one octodiff fleet, made with openssl.
#
#   deploy/secure/make-certs.sh [-o DIR] [-H HOST]... [-d DAYS] [-r] ROBOT...
#
# Writes into DIR (default deploy/secure/certs, which git ignores):
#   ca.crt ca.key              the fleet's private CA (made once; later runs reuse it)
#   router.crt router.key      the router's certificate: SAN localhost, 127.0.0.1 and each -H
#   planner.crt planner.key    CN=planner (the only node allowed to write World Model keys)
#   ROBOT.crt ROBOT.key        CN=ROBOT, one per robot named on the command line
#   passwords.txt              the router's user:password dictionary (user = CN)
#
# Existing certificates and passwords are kept, so adding a robot is one more run with its
# name. -r renews the certificate, key and password of every node named (ROBOT..., or
# "router" / "planner"): that is how a robot's credentials are rotated. Every key and
# passwords.txt is created mode 0600. These files are secrets: never commit them.
set -euo pipefail

usage() {
  sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'
  exit "${1:-0}"
}

here="$(cd "$(dirname "$0")" && pwd)"
out="$here/certs"
days=825   # the longest leaf certificate lifetime some TLS clients accept
renew=0
hosts=()
while getopts "o:H:d:rh" opt; do
  case "$opt" in
    o) out="$OPTARG" ;;
    H) hosts+=("$OPTARG") ;;
    d) days="$OPTARG" ;;
    r) renew=1 ;;
    h) usage 0 ;;
    *) usage 2 >&2 ;;
  esac
done
shift $((OPTIND - 1))

die() { echo "make-certs.sh: $*" >&2; exit 2; }

command -v openssl >/dev/null || die "openssl not found (apt-get install openssl)"
[[ "$days" =~ ^[1-9][0-9]*$ ]] || die "-d DAYS must be a positive integer, got '$days'"
# The same rule as octodiff.common.keys.validate_name: a robot name is one key chunk.
for r in "$@"; do
  [[ "$r" =~ ^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$ ]] ||
    die "robot name '$r': use 1-64 characters [A-Za-z0-9_.-], not starting with '.' or '-'"
  [[ "$r" != worldmodel ]] || die "robot name 'worldmodel' is reserved"
done
for h in "${hosts[@]}"; do
  [[ "$h" =~ ^[A-Za-z0-9.:-]+$ ]] || die "-H host '$h': expected a DNS name or an IP address"
done

umask 077
mkdir -p "$out"
# Work next to the output, so each file is replaced by an atomic rename.
tmp="$(mktemp -d "$out/.make-certs.XXXXXX")"
trap 'rm -rf "$tmp"' EXIT

newkey() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

if [[ ! -f "$out/ca.key" ]]; then
  newkey "$out/ca.key"
  openssl req -x509 -new -key "$out/ca.key" -sha256 -days $((days * 2)) \
    -subj "/CN=octodiff fleet CA" \
    -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$out/ca.crt" 2>/dev/null
  chmod 0644 "$out/ca.crt"
  echo "made CA $out/ca.crt"
fi

# named NAME: was NAME given on the command line (what -r renews)?
named() {
  local n
  for n in "${args[@]}"; do [[ "$n" == "$1" ]] && return 0; done
  return 1
}
args=("$@")
robots=()
for r in "$@"; do
  [[ "$r" == router || "$r" == planner ]] || robots+=("$r")
done

# sign NAME USAGE SAN: a key and a CA-signed certificate with CN=NAME. An existing pair is
# kept unless -r named NAME.
sign() {
  local name="$1" usage="$2" san="$3"
  if [[ -f "$out/$name.crt" ]] && ! { [[ $renew -eq 1 ]] && named "$name"; }; then
    return 0
  fi
  newkey "$tmp/$name.key"
  {
    echo "basicConstraints=critical,CA:FALSE"
    echo "keyUsage=critical,digitalSignature"
    echo "extendedKeyUsage=$usage"
    if [[ -n "$san" ]]; then echo "subjectAltName=$san"; fi
  } >"$tmp/$name.ext"
  openssl req -new -key "$tmp/$name.key" -subj "/CN=$name" -out "$tmp/$name.csr" 2>/dev/null
  openssl x509 -req -in "$tmp/$name.csr" -CA "$out/ca.crt" -CAkey "$out/ca.key" \
    -CAcreateserial -CAserial "$out/ca.srl" -days "$days" -sha256 \
    -extfile "$tmp/$name.ext" -out "$tmp/$name.crt" 2>/dev/null
  # Key and certificate replace the old pair together, so a failed run leaves the old one.
  chmod 0600 "$tmp/$name.key"
  chmod 0644 "$tmp/$name.crt"
  mv "$tmp/$name.key" "$out/$name.key"
  mv "$tmp/$name.crt" "$out/$name.crt"
  echo "made $out/$name.crt (CN=$name)"
}

san="DNS:localhost,IP:127.0.0.1"
for h in "${hosts[@]}"; do
  if [[ "$h" =~ ^[0-9.]+$ || "$h" == *:* ]]; then san+=",IP:$h"; else san+=",DNS:$h"; fi
done

sign router serverAuth "$san"
sign planner clientAuth ""
for r in "${robots[@]}"; do
  sign "$r" clientAuth ""
done

# passwords.txt: one "user:password" line per client (Zenoh's usrpwd dictionary format),
# rewritten through a temporary file so a failed run leaves the old one.
pw="$out/passwords.txt"
[[ -f "$pw" ]] || : >"$pw"
cp "$pw" "$tmp/pw"
for node in planner "${robots[@]}"; do
  if grep -q "^$node:" "$tmp/pw"; then
    { [[ $renew -eq 1 ]] && named "$node"; } || continue
    grep -v "^$node:" "$tmp/pw" >"$tmp/pw2" || true
    mv "$tmp/pw2" "$tmp/pw"
  fi
  # 24 random bytes in base64 without '/' or '+' ('=' cannot occur for 24 bytes; ':' never).
  echo "$node:$(openssl rand -base64 24 | tr '+/' '-_')" >>"$tmp/pw"
  echo "set password of $node in $pw"
done
chmod 0600 "$tmp/pw"
mv "$tmp/pw" "$pw"
