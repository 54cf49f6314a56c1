#!/usr/bin/env bash
# The `rerun` cargo feature (issue 5, and `--rerun-connect` of issue 8), run by `.ci/run`:
# - clippy on the code behind the feature, and its tests in `audit-logs` (a synthetic and a
#   real-filter session exported, what a memory sink receives);
# - the `rerun` command of the PyPI `rerun-sdk` package loads and verifies the `.rrd` that
#   `usvla audit export --rerun` writes from a session (full-size images), and shows what
#   Rerun's own MCAP importer makes of the session file itself;
# - `usvla demo --rerun-connect` streams a whole session live to a Rerun gRPC server, which
#   saves what arrives; the saved recording holds the session's entities.
# Its dependencies take about 35 minutes to build clean on two cores (release build, release
# test and clippy configurations); CI keeps them in its warm target directory.
set -euo pipefail
cd "$(dirname "$0")/../.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target}"
USVLA="$CARGO_TARGET_DIR/release/usvla"
cargo clippy --quiet -p supervisor -p audit-logs --features supervisor/rerun --all-targets -- -D warnings
cargo build --quiet --release -p supervisor --features rerun
cargo test --quiet --release -p audit-logs --features rerun --test rerun_export

if [ ! -x .venv/bin/python ]; then python3 -m venv .venv; fi
.venv/bin/pip install --quiet --disable-pip-version-check "rerun-sdk==0.36.3"
RERUN=.venv/bin/rerun
"$RERUN" analytics disable > /dev/null 2>&1 || true

work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
cargo run --quiet --release -p audit-logs --example write_session -- "$work/session.mcap" 100 full > /dev/null

start=$(date +%s.%N)
"$USVLA" audit export "$work/session.mcap" --rerun "$work/session.rrd" > "$work/export.json"
end=$(date +%s.%N)
python3 - "$work/export.json" "$work/session.mcap" "$start" "$end" <<'PY'
import json, os, sys
r = json.load(open(sys.argv[1]))
assert r["complete_file"] and not r["records_undecodable"], r
assert r["records_exported"] > 1000 and r["rrd_bytes"] > 1_000_000, r
print(f"usvla audit export: {r['records_exported']} records, {os.path.getsize(sys.argv[2])} byte session -> "
      f"{r['rrd_bytes']} byte .rrd in {r['elapsed_s']:.2f} s (process {float(sys.argv[4]) - float(sys.argv[3]):.2f} s)")
PY

"$RERUN" rrd verify "$work/session.rrd"
"$RERUN" rrd stats "$work/session.rrd" > "$work/stats.txt" 2>&1
for entity in /world/tcp /world/tcp/probe /world/chunk/nominal /world/chunk/filtered /camera/ultrasound \
              /camera/side /camera/wrist /robot/force_n /tick/force_n /supervisor/state /log/faults /session; do
  grep -q "^$entity:" "$work/stats.txt" || { echo "FAILED: $entity not in the recording"; cat "$work/stats.txt"; exit 1; }
done

# Exit codes: an existing output is refused (2) and leaves it untouched.
size=$(stat -c %s "$work/session.rrd")
set +e; "$USVLA" audit export "$work/session.mcap" --rerun "$work/session.rrd" > /dev/null 2> "$work/err.txt"; code=$?; set -e
[ "$code" = 2 ] && [ "$(stat -c %s "$work/session.rrd")" = "$size" ] || { echo "FAILED: overwrite exit $code"; exit 1; }

# Rerun's MCAP importer reads our session file; it has no decoder for JSON-encoded Foxglove
# schemas (only protobuf ones), so our channels arrive as raw message blobs, not as images.
"$RERUN" mcap convert "$work/session.mcap" -o "$work/imported.rrd" 2> /dev/null
"$RERUN" rrd verify "$work/imported.rrd"
"$RERUN" rrd print "$work/imported.rrd" 2> /dev/null | grep -c 'McapMessage:data' | xargs -I{} echo "rerun mcap convert: {} raw-message chunks"

# Live: a gRPC server that saves what arrives, and a demo session streaming to it.
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
# In its own process group: `rerun` is a Python launcher with the viewer binary as its child.
setsid "$RERUN" --serve-grpc --port "$port" --save "$work/live.rrd" > "$work/server.log" 2>&1 &
server=$!
trap 'kill -TERM -- "-$server" 2> /dev/null || true; rm -rf "$work"' EXIT
for _ in $(seq 50); do grep -q "Listening for gRPC" "$work/server.log" && break; sleep 0.2; done
"$USVLA" demo --out "$work/demo" --rerun-connect "127.0.0.1:$port" > "$work/demo.txt"
grep -q "live view .* 0 failed" "$work/demo.txt" || { echo "FAILED: live view"; cat "$work/demo.txt"; exit 1; }
grep "live view" "$work/demo.txt"
sleep 1
# (A background job of a script ignores SIGINT; the server writes as data arrives.)
kill -TERM -- "-$server"; wait "$server" 2> /dev/null || true
"$RERUN" rrd stats "$work/live.rrd" > "$work/live_stats.txt" 2>&1
for entity in /world/tcp /world/chunk/nominal /world/chunk/filtered /camera/ultrasound /robot/force_n \
              /tick/force_n /supervisor/state; do
  grep -q "^$entity:" "$work/live_stats.txt" || { echo "FAILED: $entity not in the live recording"; cat "$work/live_stats.txt"; exit 1; }
done
echo "rerun: usvla audit export verified, Rerun's MCAP import verified, live view of a demo session saved by a Rerun server"
