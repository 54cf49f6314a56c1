#!/usr/bin/env bash
# Peer test: the real `lerobot` 0.6.1 package (Python 3.12) loads, offline, a dataset recorded by
# `usvla record` and the same session exported by `usvla audit export --lerobot`: length,
# episodes, shapes, dtypes, the task string, every statistic, an action window through
# `delta_timestamps`, a torch DataLoader batch (lerobot-dataset/tests/check_lerobot.py); and
# `lerobot-dataset-viz --save 1` turns the episode into an .rrd that `rerun rrd verify` accepts.
#
# The environment is heavy (torch with its CUDA wheels, about 5.4 GB; a cold install took 195 s
# here plus 19 s for the viz extra), so it lives outside the clone, like the CI target
# directory, and is reused: LEROBOT_VENV (default /var/tmp/usvla-lerobot-venv).
set -euo pipefail
cd "$(dirname "$0")/../.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target}"
USVLA="$CARGO_TARGET_DIR/release/usvla"
[ -x "$USVLA" ] || cargo build --quiet --release -p supervisor

venv="${LEROBOT_VENV:-/var/tmp/usvla-lerobot-venv}"
python312=""
# A pyenv shim named python3.12 exists even where that version is not selected: take the first
# candidate that really runs Python 3.12.
for candidate in python3.12 "${PYENV_ROOT:-/root/.pyenv}"/versions/3.12*/bin/python3.12; do
  if "$candidate" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' > /dev/null 2>&1; then
    python312="$candidate"; break
  fi
done
if [ -z "$python312" ]; then
  echo "lerobot peer: no Python 3.12 on this machine (lerobot 0.6.1 requires it)" >&2
  exit 1
fi
if ! "$venv/bin/python" -c "import lerobot, rerun" > /dev/null 2>&1; then
  rm -rf "$venv"
  "$python312" -m venv "$venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check "lerobot[dataset,dataset-viz]==0.6.1"
fi

work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 HF_HOME="$work/hf"

"$USVLA" record --out "$work/recorded" --tasks 1 --subjects train-3 --start-poses 0 --jobs 1 \
  --keep-logs "$work/logs" > "$work/record.json"
"$USVLA" audit export "$work"/logs/*.mcap --lerobot "$work/exported" > "$work/export.json"
for dataset in recorded exported; do
  out="$("$venv/bin/python" lerobot-dataset/tests/check_lerobot.py "$work/$dataset" 2>&1 | grep -v -i torchcodec || true)"
  echo "$out" | tail -1
  echo "$out" | grep -q "LeRobotDataset OK" || { echo "$out" >&2; exit 1; }
done
"$venv/bin/lerobot-dataset-viz" --repo-id local/us_sessions --root "$work/recorded" --episode-index 0 \
  --num-workers 0 --save 1 --output-dir "$work/viz" > "$work/viz.log" 2>&1 || { tail -20 "$work/viz.log" >&2; exit 1; }
"$venv/bin/rerun" rrd verify "$work"/viz/*.rrd
echo "lerobot: usvla record and usvla audit export --lerobot datasets load in lerobot 0.6.1; lerobot-dataset-viz .rrd verified"
