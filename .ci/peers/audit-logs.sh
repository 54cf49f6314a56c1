#!/usr/bin/env bash
# Peer test: the Python `mcap` package (an independent reader) reads every schema and message of
# a session file we write, decodes every message as JSON, and finds the chain link in each.
set -euo pipefail
cd "$(dirname "$0")/../.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target}"
USVLA="$CARGO_TARGET_DIR/release/usvla"
[ -x "$USVLA" ] || cargo build --quiet --release -p supervisor

if [ ! -x .venv/bin/python ]; then python3 -m venv .venv; fi
.venv/bin/pip install --quiet --disable-pip-version-check "mcap==1.6.0" "lz4==4.4.5" "zstandard==0.26.0"

work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
cargo run --quiet --release -p audit-logs --example write_session -- "$work/session.mcap" 45

.venv/bin/python - "$work/session.mcap" <<'PY'
import json, sys
from mcap.reader import make_reader

path = sys.argv[1]
with open(path, "rb") as f:
    reader = make_reader(f, validate_crcs=True)
    summary = reader.get_summary()
    schemas = {s.id: s for s in summary.schemas.values()}
    for s in schemas.values():
        assert s.encoding == "jsonschema", s
        json.loads(s.data)
    names = {s.name for s in schemas.values()}
    for wanted in ["foxglove.RawImage", "foxglove.PoseInFrame", "foxglove.FrameTransform", "foxglove.Log",
                   "usvla.supervisor.Tick", "usvla.audit.Checkpoint", "usvla.audit.SessionEnd"]:
        assert wanted in names, (wanted, names)
    n = 0
    for schema, channel, message in reader.iter_messages(log_time_order=False):
        body = json.loads(message.data)
        assert body["audit"]["seq"] == message.sequence == n, (n, message.sequence)
        assert channel.message_encoding == "json"
        n += 1
    expected = sum(summary.statistics.channel_message_counts.values())
    assert n == expected and n > 0, (n, expected)
    attachments = list(reader.iter_attachments())
    assert len(attachments) == 5, attachments
    metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert "subject_pseudonym" in metadata["usvla.session"]
print(f"python mcap read {n} messages on {len(summary.channels)} channels, {len(schemas)} schemas: 1 passed, 0 failed")
PY

# The CLI's exit codes: 0 verified, 3 failed (tampered), 4 incomplete (truncated, recovered).
expect() { # expect CODE COMMAND...
  local want="$1"; shift
  set +e; "$@" > "$work/out.json" 2> "$work/err.txt"; local got=$?; set -e
  if [ "$got" != "$want" ]; then
    echo "FAILED: $* exited $got, expected $want: $(cat "$work/err.txt")"; exit 1
  fi
  # Every outcome but an error (2) comes with a JSON report on stdout.
  if [ "$want" != 2 ]; then python3 -c 'import json,sys; json.load(open(sys.argv[1]))' "$work/out.json"; fi
}
s="$work/session.mcap"
expect 0 "$USVLA" audit verify "$s"
expect 0 "$USVLA" audit summary "$s"
python3 - "$s" "$work/flipped.mcap" "$work/cut.mcap" <<'PY'
import sys
data = open(sys.argv[1], "rb").read()
flipped = bytearray(data); flipped[len(data) // 2] ^= 0x20
open(sys.argv[2], "wb").write(flipped)
open(sys.argv[3], "wb").write(data[: len(data) * 2 // 3])
PY
expect 3 "$USVLA" audit verify "$work/flipped.mcap"
expect 4 "$USVLA" audit verify "$work/cut.mcap"
expect 4 "$USVLA" audit recover "$work/cut.mcap" --out "$work/recovered.mcap"
expect 4 "$USVLA" audit verify "$work/recovered.mcap"
grep -q "cut after record" "$work/err.txt"
# The scripted session's filter requests are illustrative, so replay must refuse them.
expect 3 "$USVLA" audit replay "$s"
expect 0 "$USVLA" audit keygen --out "$work/keys"
expect 2 "$USVLA" audit keygen --out "$work/keys"
# The recovered file is still readable by the independent reader.
.venv/bin/python -c 'import sys; from mcap.reader import make_reader; r = make_reader(open(sys.argv[1], "rb"), validate_crcs=True); print(sum(1 for _ in r.iter_messages()), "messages recovered")' "$work/recovered.mcap"
echo "usvla audit CLI exit codes: 1 passed, 0 failed"
