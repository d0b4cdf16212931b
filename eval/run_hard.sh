#!/usr/bin/env bash
# The hard table's modes, one closed_loop.py run each into eval/results/hard/<mode>.json, so a
# stopped run resumes at the first mode without a file (a mode's episodes are never split across
# runs). Then the merge: controls, the step-by-step LeRobot check, the plot and eval/results/hard.json.
#   eval/run_hard.sh [MODE...]        (default: every mode of eval/configs/hard.json, in its order)
# EVAL_PY: the evaluation venv's python; TRAIN_PY: the training venv's (torch, for the LeRobot
# mode); FLASHVLA: the binary.
set -euo pipefail
cd "$(dirname "$0")/.."
EVAL_PY=${EVAL_PY:-target/eval-venv/bin/python}
TRAIN_PY=${TRAIN_PY:-$HOME/flashvla-train/bin/python}
FLASHVLA=${FLASHVLA:-target/release/flashvla}
cfg=eval/configs/hard.json
mkdir -p eval/results/hard
modes=("$@")
[ ${#modes[@]} -gt 0 ] || mapfile -t modes < <(python3 -c "import json; print('\n'.join(m['name'] for m in json.load(open('$cfg'))['modes']))")
for m in "${modes[@]}"; do
    out=eval/results/hard/$m.json
    [ -f "$out" ] && { echo "== $m: done ($out)"; continue; }
    runtime=$(python3 -c "import json; print(next(x['runtime'] for x in json.load(open('$cfg'))['modes'] if x['name'] == '$m'))")
    py=$EVAL_PY; [ "$runtime" = lerobot ] && py=$TRAIN_PY
    echo "== $m ($(date -u +%H:%M:%S))"
    MUJOCO_GL=egl "$py" eval/closed_loop.py --config $cfg --modes "$m" --skip-controls \
        --flashvla "$FLASHVLA" --out "$out.partial"
    mv "$out.partial" "$out"
done
# The merge, once every mode has its file: the controls (scripted expert, zero actions) on the same
# seeds, the step-by-step LeRobot check, eval/results/hard.json and the plot, in the config's mode
# order; then the hypotheses (eval/hypotheses.py) and the README's tables (eval/report.py).
mapfile -t all < <(python3 -c "import json; print('\n'.join(m['name'] for m in json.load(open('$cfg'))['modes']))")
files=()
for m in "${all[@]}"; do
    [ -f "eval/results/hard/$m.json" ] || { echo "== $m has no results yet: no merge"; exit 0; }
    files+=("eval/results/hard/$m.json")
done
echo "== merge ($(date -u +%H:%M:%S))"
MUJOCO_GL=egl "$EVAL_PY" eval/closed_loop.py --config $cfg --modes none --merge "${files[@]}" \
    --check-lerobot --flashvla "$FLASHVLA" --out eval/results/hard.json \
    --plot eval/results/hard-success-vs-delay.png
"$EVAL_PY" eval/report.py eval/results/hard.json
