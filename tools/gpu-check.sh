#!/usr/bin/env bash
# The GPU check, for a machine with an NVIDIA GPU, its driver and the CUDA toolkit (nvcc on PATH; or PyPI's
# wheels: see tools/cuda-build.sh). It prints what the README's GPU row quotes:
#   1. builds seeq with --features cuda (release);
#   2. runs the parity fixtures (transformers' outputs) on the GPU in f32, through the same tests as on CPU
#      (SEEQ_TEST_DEVICE=cuda): same tolerance;
#   3. scores the README's request with bf16 and f32 weights on the GPU: |q_bf16 - q_f32| <= 0.03 * max|q_f32|
#      + 1e-3 (bf16 keeps 8 bits of mantissa; the error grows with depth, so this is a sanity bound, not parity);
#   4. on a random checkpoint of the 3B shapes (SigLIP So400m + Gemma-2B, written by demo-checkpoint; about
#      12 GB on disk): the p50 latency of ScoreCandidates(N=8) with the subtask given and decoded (one robot),
#      and the throughput at 16 robots of the batched server against the unbatched one (--max-batch-size 1).
# Dry run of the plumbing on CPU (a debug build, short loads):
#   DEVICE=cpu DTYPE=f32 PRESET=demo FEATURES= CARGO_PROFILE=dev DURATION_S=3 bash tools/gpu-check.sh
set -euo pipefail
cd "$(dirname "$0")/.."

DEVICE="${DEVICE:-cuda}"
DTYPE="${DTYPE:-bf16}"
PRESET="${PRESET:-seeq3b}"
FEATURES="${FEATURES-cuda}"
WORK="${WORK:-target/gpu-check}"
CARGO_PROFILE="${CARGO_PROFILE:-release}"
OUT_DIR=$([ "$CARGO_PROFILE" = dev ] && echo debug || echo "$CARGO_PROFILE")
mkdir -p "$WORK"
FEATURE_ARGS=()
[ -n "$FEATURES" ] && FEATURE_ARGS=(--features "$FEATURES")

echo "== 1. cargo build --profile $CARGO_PROFILE ${FEATURE_ARGS[*]}"
cargo build --locked --profile "$CARGO_PROFILE" "${FEATURE_ARGS[@]}" --bin seeq
SEEQ="$PWD/target/$OUT_DIR/seeq"

echo "== 2. parity fixtures on $DEVICE (f32)"
SEEQ_TEST_DEVICE="$DEVICE" cargo test --locked --profile "$CARGO_PROFILE" "${FEATURE_ARGS[@]}" --test parity

echo "== 3. $DTYPE against f32 on $DEVICE"
score() { "$SEEQ" score --device "$DEVICE" --dtype "$1" --request tests/fixtures/requests/demo_request.json; }
python3 - "$(score f32)" "$(score "$DTYPE")" "$DTYPE" <<'PY'
import json, sys
f32, low, dtype = json.loads(sys.argv[1])["q_values"], json.loads(sys.argv[2])["q_values"], sys.argv[3]
bound = 0.03 * max(abs(q) for q in f32) + 1e-3
worst = max(abs(a - b) for a, b in zip(f32, low))
print(f"q f32 {f32}\nq {dtype} {low}\nmax |diff| {worst:.3g} (bound {bound:.3g})")
sys.exit(0 if worst <= bound and len(f32) == len(low) else 1)
PY

echo "== 4. $PRESET: latency and batching on $DEVICE ($DTYPE)"
CKPT="$WORK/$PRESET"
[ -f "$CKPT/config.json" ] || "$SEEQ" demo-checkpoint --preset "$PRESET" --out "$CKPT"
free_port() { python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
PIDS=()
trap 'kill "${PIDS[@]}" 2>/dev/null || true' EXIT
serve() { # serve NAME EXTRA_ARGS...: starts a server; PORT is its port once it is SERVING
  local name=$1; shift
  local port metrics
  port=$(free_port); metrics=$(free_port); PORT=
  "$SEEQ" serve --checkpoint "$CKPT" --device "$DEVICE" --dtype "$DTYPE" --grpc-addr "127.0.0.1:$port" \
    --metrics-addr "127.0.0.1:$metrics" --startup-checkpoint configured "$@" > "$WORK/$name.log" 2>&1 &
  PIDS+=($!)
  for _ in $(seq 1800); do
    if grep -q "model loaded and warmed up: SERVING" "$WORK/$name.log"; then
      PORT=$port; return 0
    fi
    kill -0 "${PIDS[-1]}" 2>/dev/null || break
    sleep 1
  done
  echo "gpu-check: the $name server did not come up; see $WORK/$name.log" >&2; return 1
}
serve batched; BATCHED=$PORT
serve unbatched --max-batch-size 1; UNBATCHED=$PORT
bench() { "$SEEQ" bench --target "127.0.0.1:$1" --duration-s "${DURATION_S:-20}" "${@:2}"; }
echo "-- one robot, subtask given (p50 is ScoreCandidates' latency)"
bench "$BATCHED" --robots 1 --rate-hz 1000 --decode-every 0
echo "-- one robot, subtask decoded on every call"
bench "$BATCHED" --robots 1 --rate-hz 1000 --decode-every 1
echo "-- 16 robots, closed loop, decode every 4th call: batched, then unbatched"
bench "$BATCHED" --robots 16 --rate-hz 1000 --decode-every 4
bench "$UNBATCHED" --robots 16 --rate-hz 1000 --decode-every 4
echo "gpu-check: ok"
