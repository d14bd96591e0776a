#!/usr/bin/env bash
# The GPU checks of the model (docs/model.md, "GPU"), as one short script for a machine with
# one NVIDIA GPU and PyTorch but no network (the lent device machines), run from the
# repository root:
#
#   make gpu-wheels                 # here, once: wheels of what such a machine lacks -> .whl/
#   bash cluster/gpu-check.sh       # there; the device tool: carry .whl, timeout 420 s
#
# 1. versions and the card (nvidia-smi);
# 2. the learner at the config's size: fp32 eager and the fast path, interleaved
#    (`python -m mtd.bench learner`), seconds per full update and so updates/s;
# 3. a short real training run (`python -m mtd.bench training`): Multi-Task Crafter, prefill,
#    then learner updates on replayed batches, updates/s and env steps/s end to end;
# 4. a profile of one fast-path update;
# 5. the fast path eager against the same under torch.compile (run.compile=true: encoder,
#    decoder, the recurrent steps), interleaved in one process, and the compilation time.
#
# Each step has its own time limit, so a hang costs that step only, and all steps share one
# budget (MTD_CHECK_BUDGET seconds from the start, 390 by default, under the device call's
# 420 s): a step runs for at most what is left of it, and one that would get less than
# MTD_CHECK_MIN_STEP seconds (20) is skipped and listed as such, so the script ends within
# the budget with the most important steps (in the order above) done. Every step's output
# goes to $OUT (default gpu-check-out/, outside runs/, which mtd.report reads as run
# directories) as it is printed, and summary.txt lists which steps passed; the script fails
# when any step failed or was skipped. Settings (environment): MTD_CHECK_DEVICE (cuda),
# MTD_CHECK_CONFIG (paper), MTD_CHECK_TRAIN_CONFIG (the same), MTD_CHECK_REPEATS (20),
# MTD_CHECK_UPDATES (300), MTD_CHECK_PREFILL (the config's), MTD_CHECK_COMPILE (1; 0 skips
# step 5), MTD_CHECK_LIMIT (seconds per step, 150), MTD_CHECK_BUDGET (390),
# MTD_CHECK_MIN_STEP (20), MTD_CHECK_WHEELS (.whl), PYTHON (python3).
# tests/test_gpu_check.py runs it on CPU with the test and tiny presets.
set -u -o pipefail
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1
OUT=${OUT:-gpu-check-out}
DEVICE=${MTD_CHECK_DEVICE:-cuda}
CONFIG=${MTD_CHECK_CONFIG:-paper}
TRAIN_CONFIG=${MTD_CHECK_TRAIN_CONFIG:-$CONFIG}
REPEATS=${MTD_CHECK_REPEATS:-20}
UPDATES=${MTD_CHECK_UPDATES:-300}
PREFILL=${MTD_CHECK_PREFILL:-}
COMPILE=${MTD_CHECK_COMPILE:-1}
LIMIT=${MTD_CHECK_LIMIT:-150}
BUDGET=${MTD_CHECK_BUDGET:-390}
MIN_STEP=${MTD_CHECK_MIN_STEP:-20}
DEADLINE=$(( $(date +%s) + BUDGET ))
PY=${PYTHON:-python3}
mkdir -p "$OUT"
: >"$OUT/summary.txt"

WHEELS=${MTD_CHECK_WHEELS:-.whl}
if ls "$WHEELS"/*.whl >/dev/null 2>&1; then
    SITE=${TMPDIR:-/tmp}/mtd-site
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
        --target "$SITE" "$WHEELS"/*.whl || { echo "wheel install failed" | tee "$OUT/summary.txt"; exit 1; }
    export PYTHONPATH=$SITE${PYTHONPATH:+:$PYTHONPATH}
fi
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}

step() {  # step NAME COMMAND...: runs it under the time limit, output to $OUT/NAME.txt
    local name=$1 rc start limit
    shift
    start=$(date +%s)
    limit=$(( DEADLINE - start ))
    if [ "$limit" -gt "$LIMIT" ]; then limit=$LIMIT; fi
    if [ "$limit" -lt "$MIN_STEP" ]; then
        echo "$name: skipped, ${limit} s left of the ${BUDGET} s budget" | tee -a "$OUT/summary.txt"
        return
    fi
    echo "== $name (limit ${limit} s): $*" | tee "$OUT/$name.txt"
    timeout "$limit" "$@" 2>&1 | tee -a "$OUT/$name.txt"
    rc=$?
    echo "$name: exit $rc in $(( $(date +%s) - start )) s" | tee -a "$OUT/summary.txt"
}

step versions "$PY" -c "import sys, torch, numpy, numba, gymnasium, crafter, mtd; \
print('python', sys.version.split()[0], 'torch', torch.__version__, 'cuda', torch.version.cuda, \
'numpy', numpy.__version__, 'numba', numba.__version__, 'gymnasium', gymnasium.__version__, \
'from', gymnasium.__file__, 'crafter from', crafter.__file__); \
print('devices', [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())])"
if command -v nvidia-smi >/dev/null; then nvidia-smi >"$OUT/nvidia-smi.txt" 2>&1; fi

step learner "$PY" -m mtd.bench learner --config "$CONFIG" --device "$DEVICE" --threads 0 \
    --repeats "$REPEATS" --warmup 3
step training "$PY" -m mtd.bench training --config "$TRAIN_CONFIG" --device "$DEVICE" \
    --updates "$UPDATES" ${PREFILL:+--prefill "$PREFILL"} --json "$OUT/training.json"
step profile "$PY" -m mtd.bench learner --config "$CONFIG" --device "$DEVICE" --threads 0 \
    --skip-fp32 --repeats 3 --warmup 2 --profile --rows 25
if [ "$COMPILE" != 0 ]; then
    step compile "$PY" -m mtd.bench learner --config "$CONFIG" --device "$DEVICE" --threads 0 \
        --skip-fp32 --compile-ab --repeats "$REPEATS" --warmup 3
fi
cat "$OUT/summary.txt"
! grep -qv "exit 0 " "$OUT/summary.txt"
