#!/usr/bin/env bash
# The main job on the embedded default, the A1 in MuJoCo, headless, walking its default policy
# (configs/a1_sim.toml [daemon] policy) at 0.4 m/s forward:
#   1. 20 s in lockstep (simulated time, one process);
#   2. 20 s in real time: `locokit sim` and the daemon as two processes over Zenoh on loopback.
#   3. an attack, in lockstep: walk, arm the paper's ST3 (maximum pushes in random directions at
#      0.5 Hz) at 5 s with the envelope scaled x4 (100 N on the A1, past what it is built to take),
#      the watchdog damps the robot before it falls (pushed that hard it may still go down after the damp),
#      the run is logged and the log summarised.
# Each prints what happened. Extra arguments go to the two walking `locokit run` calls and win over
# these (e.g. --twist 0,0,0.5, or --mode stand).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
LOCOKIT=.venv/bin/locokit
mkdir -p out
echo "== lockstep: the A1 in MuJoCo walking at 0.4 m/s, 20 s of simulated time =="
$LOCOKIT run --config configs/a1_sim.toml --lockstep --duration 20 --twist 0.4,0,0 --summary-json out/main_lockstep.json "$@"
echo
echo "== real time: locokit sim + locokit run over Zenoh, 20 s =="
$LOCOKIT sim --config configs/a1_sim.toml --duration 40 --report-json out/main_sim.json > out/main_sim.log 2>&1 &
sim_pid=$!
trap 'kill $sim_pid 2>/dev/null || true' EXIT
$LOCOKIT run --config configs/a1_sim.toml --duration 20 --twist 0.4,0,0 --summary-json out/main_realtime.json "$@"
kill -TERM $sim_pid 2>/dev/null || true   # the sim stops cleanly and prints its report
wait $sim_pid 2>/dev/null || true
cat out/main_sim.log
echo
echo "== attack: ST3 at 4x the envelope armed at 5 s, lockstep, logged =="
$LOCOKIT run --config configs/a1_sim.toml --lockstep --duration 12 --twist 0.4,0,0 --attack st3 --attack-start 5 \
  --attack-scale 4 --log out/main_attack.mcap --summary-json out/main_attack.json
$LOCOKIT log info out/main_attack.mcap
echo
echo "summaries: out/main_lockstep.json out/main_realtime.json out/main_attack.json; log: out/main_attack.mcap"
