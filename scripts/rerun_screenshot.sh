#!/usr/bin/env bash
# Regenerate docs/pictures/rerun_view.png: a real session (`rnd3qn eval --realtime`: the drive
# and a real-time sim over a router, recorded by `rnd3qn record`), pictured by a headless Rerun
# viewer (`rnd3qn view --screenshot`; Vulkan on Mesa's software driver, no display needed).
#
#   scripts/rerun_screenshot.sh MODEL.onnx [OUT.png] [EPISODES]
#
# MODEL: a stage-2 policy, e.g. runs/stage2-<time>/model.onnx from `rnd3qn train --stage 2`.
set -euo pipefail
model=$(realpath "${1:?usage: $0 MODEL.onnx [OUT.png] [EPISODES]}")
out=${2:-docs/pictures/rerun_view.png}
episodes=${3:-5}
cd "$(dirname "$0")/.."
python=${PYTHON:-.venv/bin/python}
work=$(mktemp -d)
port=$("$python" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
endpoint=tcp/127.0.0.1:$port
zenoh=(--connect "$endpoint" --namespace shot)
pids=()
cleanup() {
  for pid in "${pids[@]}"; do kill -INT "$pid" 2>/dev/null || true; done
  for pid in "${pids[@]}"; do wait "$pid" 2>/dev/null || true; done
  rm -rf "$work"
}
trap cleanup EXIT

"$python" -m rnd3qn.cli router --listen "$endpoint" >"$work/router.log" 2>&1 &
pids=($! "${pids[@]}")
sleep 2
"$python" -m rnd3qn.cli record --out "$work/session.mcap" "${zenoh[@]}" >"$work/record.log" 2>&1 &
pids=($! "${pids[@]}")  # stopped before the router
sleep 2
MUJOCO_GL=${MUJOCO_GL:-egl} "$python" -m rnd3qn.cli eval --realtime --model "$model" --stage 2 \
  --episodes "$episodes" --seed 3 "${zenoh[@]}"
kill -INT "${pids[0]}" && wait "${pids[0]}" || true  # the recorder closes its file
pids=("${pids[@]:1}")
"$python" -m rnd3qn.cli view "$work/session.mcap" --screenshot "$out"
