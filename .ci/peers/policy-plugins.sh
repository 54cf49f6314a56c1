#!/usr/bin/env bash
# Peer test of the openpi wire protocol against the Python reference packages:
#  1. the Python `openpi-client` against `usvla policy serve --policy hold` receives (50, 6);
#  2. `usvla policy check` (our client) against a policy served by the Python `openpi-server`;
#  3. round-trip latency of both clients against the same (our) server, as a ratio.
set -euo pipefail
cd "$(dirname "$0")/../.."
USVLA="${USVLA:-${CARGO_TARGET_DIR:-target}/release/usvla}"  # USVLA=PATH to test another build
[ -x "$USVLA" ] || { echo "policy-plugins peer: $USVLA missing; run cargo build --release --workspace" >&2; exit 1; }
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/pip install -q --disable-pip-version-check \
    openpi-client==0.1.2 openpi-server==0.1.0 numpy==1.26.4 msgpack==1.2.4 websockets==17.4 \
    dm-tree==0.1.10 pillow==13.0.0 typing-extensions==4.16.0  # openpi-client needs it but does not declare it
PY=.venv/bin/python
HERE=.ci/peers/policy-plugins

command -v openssl >/dev/null || { echo "policy-plugins peer: openssl missing (test certificates)" >&2; exit 1; }
TMP=$(mktemp -d)

free_port() { "$PY" -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
# wait_healthy PORT [tls]: GET /healthz answers (over TLS trusting the test CA).
wait_healthy() {
    local url="http://127.0.0.1:$1/healthz" context=None
    [ "${2:-}" = tls ] && url="https://localhost:$1/healthz" context="ssl.create_default_context(cafile='$TMP/ca.pem')"
    for _ in $(seq 1 100); do
        "$PY" -c "import ssl, urllib.request; urllib.request.urlopen('$url', timeout=1, context=$context)" 2>/dev/null && return 0
        sleep 0.1
    done
    echo "policy-plugins peer: server on port $1 never became healthy" >&2; return 1
}
PIDS=()
cleanup() { for p in "${PIDS[@]}"; do kill "$p" 2>/dev/null || true; done; rm -rf "$TMP"; }
trap cleanup EXIT

# A test CA, another CA, and a server certificate for localhost (not 127.0.0.1) from the first.
new_ca() {
    openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 1 -subj "/CN=$2" \
        -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign" \
        -keyout "$TMP/$1.key" -out "$TMP/$1.pem" 2>/dev/null
}
new_ca ca "usvla peer CA"
new_ca other-ca "another CA"
openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=localhost" \
    -keyout "$TMP/server.key" -out "$TMP/server.csr" 2>/dev/null
printf 'subjectAltName=DNS:localhost\nbasicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth\n' >"$TMP/server.ext"
openssl x509 -req -in "$TMP/server.csr" -CA "$TMP/ca.pem" -CAkey "$TMP/ca.key" -CAcreateserial \
    -days 1 -extfile "$TMP/server.ext" -out "$TMP/server.pem" 2>/dev/null
PIN="SHA256:$(openssl x509 -in "$TMP/server.pem" -outform DER | sha256sum | cut -d' ' -f1)"
export USVLA_PEER_KEY="peer-key-$RANDOM$RANDOM"

echo "== 1. Python openpi-client -> usvla policy serve"
P1=$(free_port)
"$USVLA" policy serve --policy hold --port "$P1" --host 127.0.0.1 &
PIDS+=($!)
wait_healthy "$P1"
"$PY" "$HERE/openpi_client_vs_usvla.py" "$P1" 5 >/dev/null
echo "Python openpi-client against usvla policy serve: ok, (50, 6) <f4, traceback + 1011 on error"

echo "== 2. usvla policy check -> Python openpi-server"
P2=$(free_port)
"$PY" "$HERE/openpi_server_policy.py" "$P2" &
PIDS+=($!)
wait_healthy "$P2"
CHECK=$("$USVLA" policy check "ws://127.0.0.1:$P2")
echo "$CHECK" | "$PY" -c '
import json, sys
r = json.load(sys.stdin)
assert r["ok"], r
assert r["inference"]["rows"] == 50 and r["inference"]["cols"] == 6, r["inference"]
assert r["inference"]["dtype"] == "<f4", r["inference"]
assert r["handshake"]["metadata"]["name"] == "python-drift", r["handshake"]
print("usvla client against openpi-server: ok,", r["inference"]["rows"], "x", r["inference"]["cols"], r["inference"]["dtype"])
'

echo "== 3. round trip, 480x640 ultrasound + two 224x224 RGB, (50, 6) reply, same server"
# Alternate the two clients in rounds so that machine load affects both alike.
ROUNDS=()
for _ in 1 2 3 4 5; do
    ROUNDS+=("$("$PY" "$HERE/openpi_client_vs_usvla.py" "$P1" 40)")
    ROUNDS+=("$("$USVLA" policy check "ws://127.0.0.1:$P1" --repeat 40)")
done
printf '%s\n' "${ROUNDS[@]}" | "$PY" "$HERE/round_medians.py" clients
echo "== 4. Python openpi-client with api_key -> usvla policy serve --api-key-env, ws and wss"
P3=$(free_port)
"$USVLA" policy serve --policy hold --host 127.0.0.1 --port "$P3" --api-key-env USVLA_PEER_KEY 2>"$TMP/serve-key.log" &
PIDS+=($!)
P4=$(free_port)
"$USVLA" policy serve --policy hold --host 127.0.0.1 --port "$P4" --api-key-env USVLA_PEER_KEY \
    --tls-cert "$TMP/server.pem" --tls-key "$TMP/server.key" 2>"$TMP/serve-tls.log" &
PIDS+=($!)
wait_healthy "$P3"
wait_healthy "$P4" tls
"$PY" "$HERE/openpi_client_api_key.py" "$P3" "$USVLA_PEER_KEY"
"$PY" "$HERE/openpi_client_api_key.py" "$P4" "$USVLA_PEER_KEY" "$TMP/ca.pem"
grep -q "certificate $PIN, API key required" "$TMP/serve-tls.log" \
    || { echo "usvla policy serve did not print the pin openssl computes ($PIN):" >&2; cat "$TMP/serve-tls.log" >&2; exit 1; }
echo "usvla policy serve prints the certificate pin openssl computes: $PIN"

echo "== 5. usvla policy check openpis:// -> Python openpi-server behind TLS"
P5=$(free_port)
"$PY" "$HERE/openpi_server_policy.py" "$P5" "$TMP/server.pem" "$TMP/server.key" &
PIDS+=($!)
wait_healthy "$P5" tls
for trust in "--tls-ca $TMP/ca.pem" "--tls-pin $PIN"; do
    # shellcheck disable=SC2086 # the option and its value
    "$USVLA" policy check "openpis://localhost:$P5" $trust | PIN="$PIN" "$PY" -c '
import json, os, sys
r = json.load(sys.stdin)
assert r["ok"], r
assert (r["inference"]["rows"], r["inference"]["cols"]) == (50, 6), r["inference"]
assert r["handshake"]["metadata"]["name"] == "python-drift", r["handshake"]
assert r["handshake"]["tls_certificate"] == os.environ["PIN"], r["handshake"]
'
    echo "usvla client against openpi-server over TLS with ${trust%% *}: ok, 50 x 6"
done
# refused NEEDLE URL OPTIONS...: the check fails with one line that contains NEEDLE.
refused() {
    local needle=$1 out
    shift
    if out=$("$USVLA" policy check "$@" 2>&1 >/dev/null); then
        echo "policy-plugins peer: usvla policy check $* was not refused" >&2; return 1
    fi
    [ "$(printf '%s\n' "$out" | wc -l)" -eq 1 ] || { echo "not one line: $out" >&2; return 1; }
    case "$out" in *"$needle"*) echo "refused: $out" ;; *) echo "expected \"$needle\": $out" >&2; return 1 ;; esac
}
refused "not issued by the configured CA (unknown issuer)" "openpis://localhost:$P5" --tls-ca "$TMP/other-ca.pem"
refused "not valid for the name 127.0.0.1 (name mismatch; it names localhost)" "openpis://127.0.0.1:$P5" --tls-ca "$TMP/ca.pem"
refused "does not match the pinned SHA256:$(printf '0%.0s' $(seq 64))" "openpis://localhost:$P5" --tls-pin "SHA256:$(printf '0%.0s' $(seq 64))"
refused "closed the connection during the TLS handshake" "openpis://127.0.0.1:$P2"
refused "the policy server requires an API key (HTTP 401)" "openpis://localhost:$P4" --tls-ca "$TMP/ca.pem"

echo "== 6. ws against wss (TLS and an API key), usvla client and server, hold policy"
ROUNDS=()
for _ in 1 2 3; do
    ROUNDS+=("$("$USVLA" policy check "ws://127.0.0.1:$P1" --repeat 40)")
    ROUNDS+=("$("$USVLA" policy check "openpis://localhost:$P4" --tls-ca "$TMP/ca.pem" --api-key-env USVLA_PEER_KEY --repeat 40)")
done
printf '%s\n' "${ROUNDS[@]}" | "$PY" "$HERE/round_medians.py" tls
echo "policy-plugins peer: all checks passed"
