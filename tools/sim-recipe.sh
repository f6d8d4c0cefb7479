#!/usr/bin/env bash
# The steering experiment of `seeq sim` end to end (README, "Steering a simulated robot"): record base-policy
# rollouts, train SeeQ and two baselines of the paper's objectives table on them (subtask-level SARSA and
# task-level Monte-Carlo), serve each, and evaluate every arm on the same seeded episodes. Prints the table and
# leaves everything under $OUT (data/, <objective>/ runs, eval/ plots, eval.json).
#
# Sizes are environment variables; the defaults are the README's run (about 80 minutes on 2 cores):
#   RECORD_EPISODES=400 STEPS=800 EVAL_EPISODES=200 OUT=runs/sim bash tools/sim-recipe.sh
# INSTALL_BUILTIN=1 copies the SeeQ critic into assets/critics/sim/ (what `seeq serve --builtin sim` serves,
# after a rebuild). SEEQ_BIN: a prebuilt binary (default: build target/release/seeq).
set -euo pipefail
cd "$(dirname "$0")/.."

OUT=${OUT:-runs/sim}
RECORD_EPISODES=${RECORD_EPISODES:-400}
STEPS=${STEPS:-800}
BATCH_SIZE=${BATCH_SIZE:-32}
EVAL_EPISODES=${EVAL_EPISODES:-200}
EVAL_SEED=${EVAL_SEED:-0}
# Discounts per second: 0.999^450 = 0.64 (the paper's 150 Hz clock makes a second's delay cost 14%, too little
# for a small critic to rank half-second mistakes by).
REFERENCE_HZ=${REFERENCE_HZ:-450}
OBJECTIVES=(seeq-td-bon subtask-sarsa task-mc)
ARMS=(seeq sarsa mc)

if [ -z "${SEEQ_BIN:-}" ]; then
  cargo build --release --locked
  SEEQ_BIN=$PWD/target/release/seeq
fi
seeq() { "$SEEQ_BIN" "$@"; }

started=$(date +%s)
mkdir -p "$OUT"
rm -rf "$OUT/data" "$OUT/init"
echo "== recording $RECORD_EPISODES base-policy episodes"
seeq sim record --episodes "$RECORD_EPISODES" --out "$OUT/data"
seeq demo-checkpoint --preset sim --out "$OUT/init"

for objective in "${OBJECTIVES[@]}"; do
  echo "== training $objective ($STEPS steps of $BATCH_SIZE)"
  rm -rf "${OUT:?}/$objective"
  seeq train --dataset "$OUT/data" --init "$OUT/init" --out "$OUT/$objective" --objective "$objective" \
    --steps "$STEPS" --batch-size "$BATCH_SIZE" --lr 5e-4 --lr-end 5e-5 --warmup-steps 30 \
    --reference-hz "$REFERENCE_HZ" --log-every 50
done

pids=()
trap 'kill "${pids[@]}" 2>/dev/null || true' EXIT
critics=()
port=${BASE_PORT:-50061}
for i in "${!OBJECTIVES[@]}"; do
  objective=${OBJECTIVES[$i]}
  # The binary itself, not the `seeq` function: $! is then the server, which the trap stops.
  "$SEEQ_BIN" serve --checkpoint "$OUT/$objective/checkpoints/last" --grpc-addr "127.0.0.1:$port" \
    --metrics-addr "127.0.0.1:$((port + 1000))" > "$OUT/serve-$objective.log" 2>&1 &
  pids+=($!)
  critics+=(--critic "${ARMS[$i]}=127.0.0.1:$port")
  port=$((port + 1))
done

echo "== evaluating base and ${ARMS[*]} on $EVAL_EPISODES episodes (seeds $EVAL_SEED..)"
# sim eval waits for servers that are still loading.
seeq sim eval --episodes "$EVAL_EPISODES" --seed "$EVAL_SEED" "${critics[@]}" --plots "$OUT/eval" --json \
  > "$OUT/eval.json"
python3 - "$OUT/eval.json" base "${ARMS[@]}" <<'PY'
import json, sys
arms = json.load(open(sys.argv[1]))["arms"]
print(f"{'arm':<8} {'success':>14} {'95% CI (Wilson)':>18} {'subtasks':>9}")
for name in sys.argv[2:]:
    a = arms[name]
    lo, hi = a["ci95"]
    print(f"{name:<8} {a['successes']:>4}/{a['episodes']:<4} {100 * a['success_rate']:5.1f}% "
          f"{100 * lo:8.1f}% - {100 * hi:5.1f}% {a['mean_subtasks_completed']:9.2f}")
PY
echo "plots: $OUT/eval/success.png, $OUT/eval/value-curve.png; $(( ($(date +%s) - started) / 60 )) min"

if [ "${INSTALL_BUILTIN:-0}" = 1 ]; then
  for f in config.json model.safetensors tokenizer.json norm_stats.json; do
    cp "$OUT/seeq-td-bon/checkpoints/last/$f" "assets/critics/sim/$f"
  done
  echo "installed $OUT/seeq-td-bon/checkpoints/last as the built-in sim critic (rebuild to embed it)"
fi
