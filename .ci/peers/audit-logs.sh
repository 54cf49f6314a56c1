#!/usr/bin/env bash
# Peer test: the Python `mcap` package (an independent reader) reads every schema and message of
# a session file we write, decodes every message as JSON, and finds the chain link in each.
set -euo pipefail
cd "$(dirname "$0")/../.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target}"
USVLA="$CARGO_TARGET_DIR/release/usvla"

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

"$USVLA" audit verify "$work/session.mcap" > /dev/null
echo "usvla audit verify: 1 passed, 0 failed"
