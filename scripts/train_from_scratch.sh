#!/usr/bin/env bash
# Train a robot's push-robust locomotion policy from nothing, the three stages in order, and print
# each stage's wall time and the total (issue 3's bar: 45 minutes on this 2-core machine):
#   1. locokit train-policy    configs/train/<robot>_flat_700.toml          (PPO, 701 iterations)
#   2. locokit train-adversary configs/attack/<robot>_flat_700_base_force.toml (the pusher, 80 iterations)
#   3. locokit robustify       configs/robustify/<robot>_flat_700_push.toml  (finetune against it)
# then evaluates the result against the bar (walk, tracking, 400 push trials at seeds 0 and 1).
# Every stage writes its checkpoints under runs/ and exports into configs/policies/ or
# configs/adversaries/ (overwriting the committed artefacts, which this command re-creates).
#   bash scripts/train_from_scratch.sh a1          # or anymal_c; --no-eval skips the evaluation
set -euo pipefail
cd "$(dirname "$0")/.."
robot="${1:-}"
case "$robot" in
    a1 | anymal_c) ;;
    *) echo "usage: bash scripts/train_from_scratch.sh {a1|anymal_c} [--no-eval]" >&2; exit 2 ;;
esac
bash scripts/setup.sh
LOCOKIT=.venv/bin/locokit
stage() {  # stage NAME COMMAND...: run it, print its minutes
    local name=$1 t0 t1
    shift
    t0=$(date +%s)
    "$@"
    t1=$(date +%s)
    echo "$name $(( t1 - t0 ))" >> "$times"
    echo "== $name: $(( (t1 - t0) / 60 )) min $(( (t1 - t0) % 60 )) s =="
}
mkdir -p runs
times="runs/train_from_scratch_${robot}.times"
: > "$times"
stage train-policy $LOCOKIT train-policy --config "configs/train/${robot}_flat_700.toml" --no-progress
stage train-adversary $LOCOKIT train-adversary --config "configs/attack/${robot}_flat_700_base_force.toml" --no-progress
stage robustify $LOCOKIT robustify --config "configs/robustify/${robot}_flat_700_push.toml" --no-progress
total=$(awk '{ s += $2 } END { print s }' "$times")
echo "== ${robot}: $(( total / 60 )) min $(( total % 60 )) s of training from scratch (stages in $times) =="
if [ "${2:-}" != "--no-eval" ]; then
    policy="configs/policies/${robot}_flat_700_push"
    $LOCOKIT eval-policy --config "configs/${robot}_sim.toml" --policy "$policy/policy.toml" --jobs 2 \
        --json "$policy/evaluation.json" --card "$policy/CARD.md"
    $LOCOKIT eval-policy --config "configs/${robot}_sim.toml" --policy "$policy/policy.toml" --suite push \
        --jobs 2 --seed 1 --json "runs/${robot}_flat_700_push_seed1.json"
fi
