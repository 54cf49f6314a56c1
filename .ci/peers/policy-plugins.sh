#!/usr/bin/env bash
# Peer test of the openpi wire protocol against the Python reference packages:
#  1. the Python `openpi-client` against `usvla policy serve --policy hold` receives (50, 6);
#  2. `usvla policy check` (our client) against a policy served by the Python `openpi-server`;
#  3. round-trip latency of both clients against the same (our) server, as a ratio.
set -euo pipefail
cd "$(dirname "$0")/../.."
USVLA="${CARGO_TARGET_DIR:-target}/release/usvla"
[ -x "$USVLA" ] || { echo "policy-plugins peer: $USVLA missing; run cargo build --release --workspace" >&2; exit 1; }
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/pip install -q --disable-pip-version-check \
    openpi-client==0.1.2 openpi-server==0.1.0 numpy==1.26.4 msgpack==1.2.4 websockets==17.4 \
    dm-tree==0.1.10 pillow==13.0.0 typing-extensions==4.16.0  # openpi-client needs it but does not declare it
PY=.venv/bin/python
HERE=.ci/peers/policy-plugins

free_port() { "$PY" -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
wait_healthy() {
    for _ in $(seq 1 100); do
        "$PY" -c "import urllib.request,sys; urllib.request.urlopen('http://127.0.0.1:$1/healthz', timeout=1)" 2>/dev/null && return 0
        sleep 0.1
    done
    echo "policy-plugins peer: server on port $1 never became healthy" >&2; return 1
}
PIDS=()
cleanup() { for p in "${PIDS[@]}"; do kill "$p" 2>/dev/null || true; done; }
trap cleanup EXIT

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
printf '%s\n' "${ROUNDS[@]}" | "$PY" -c '
import json, statistics, sys
text, docs, dec, i = sys.stdin.read(), [], json.JSONDecoder(), 0
while i < len(text):
    if text[i].isspace():
        i += 1
        continue
    doc, i = dec.raw_decode(text, i)
    docs.append(doc)
py = [t for d in docs if "python_openpi_client_round_trip_ms" in d for t in d["python_openpi_client_round_trip_ms"]["samples"]]
ours = [t for d in docs if "inference" in d for t in d["inference"]["round_trip_ms"]["samples"]]
print(json.dumps({"samples_each": len(ours),
                  "usvla_client_median_ms": round(statistics.median(ours), 3),
                  "python_openpi_client_median_ms": round(statistics.median(py), 3),
                  "python_over_usvla_ratio": round(statistics.median(py) / statistics.median(ours), 2)}))
'
echo "policy-plugins peer: all checks passed"
