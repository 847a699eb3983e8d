#!/usr/bin/env bash
# One prepared run on a GPU machine (issue 11): bicmp's first fidelity check on real hardware
# and its speed against the official PyTorch code on the same GPU, in one run.
#
#   benches/gpu.sh --bicmp PATH/bicmp --repo PATH/Bi-CMPStereo [--out DIR] [--size HxW]
#                  [--reps N] [--python python3] [--device cuda|cpu] [--skip-official]
#                  [--skip-case3]   (case 3 takes minutes on a software adapter)
#                  [--skip-tune] [--tune-limit SECONDS]   (bicmp tune, 150 s at most by default)
#
# Needs: the bicmp binary built elsewhere (release), a Vulkan loader and the GPU's ICD (e.g.
# VK_DRIVER_FILES=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json), a checkout of
# github.com/xnh97/Bi-CMPStereo (read in place, never copied), and for the official forward a
# Python with torch, einops, numpy and safetensors. Run from a bicmp checkout (it reads
# tests/data/golden and benches/official_forward.py). No cargo is needed.
#
# Steps (budget: under 8 minutes on an H100-class GPU at 480x640):
#   1. bicmp info (the adapter, its subgroup sizes, what --kernels auto picks);
#   2. golden case 2 (80x144) on the GPU with --kernels portable and --kernels subgroup, in
#      f16 (--precision f16, where the adapter has SHADER_F16), and case 3 (480x640) in f32,
#      each against the official outputs stored in the case file, within the golden tests'
#      bounds (f16: the measured f16 bounds; `bicmp run-tensors --check`);
#   3. bicmp tune at --size and at case 2's 144x80 (the cache goes to OUT/tune.json; each
#      killed after --tune-limit, and then not written), golden case 2 with that cache, and
#      bicmp bench model at --size in f32 with the class defaults (--no-tune-cache) and with
#      the cache, and in f16 (JSON);
#   4. benches/official_forward.py at --size in fp32-strict, tf32 and fp16-autocast (JSON);
#   5. a table of the medians and their ratios to the official fp32-strict time.
# Everything is written under --out (default ./gpu-bench-out); the table also to stdout.
# A failing fidelity check is reported in the table and makes the script exit non-zero
# after the timings ran.
set -u -o pipefail

BICMP="" REPO="" OUTDIR="gpu-bench-out" SIZE="480x640" REPS=10 PY=python3 DEVICE=cuda
SKIP_OFFICIAL=0 SKIP_CASE3=0 SKIP_TUNE=0 TUNE_LIMIT=150
while [ $# -gt 0 ]; do
    case "$1" in
        --bicmp) BICMP=$2; shift 2 ;;
        --repo) REPO=$2; shift 2 ;;
        --out) OUTDIR=$2; shift 2 ;;
        --size) SIZE=$2; shift 2 ;;
        --reps) REPS=$2; shift 2 ;;
        --python) PY=$2; shift 2 ;;
        --device) DEVICE=$2; shift 2 ;;
        --skip-official) SKIP_OFFICIAL=1; shift ;;
        --skip-case3) SKIP_CASE3=1; shift ;;
        --skip-tune) SKIP_TUNE=1; shift ;;
        --tune-limit) TUNE_LIMIT=$2; shift 2 ;;
        -h|--help) sed -n '2,29p' "$0"; exit 0 ;;
        *) echo "error: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
done
HERE=$(cd "$(dirname "$0")/.." && pwd)
[ -x "$BICMP" ] || { echo "error: --bicmp $BICMP is not an executable" >&2; exit 2; }
if [ "$SKIP_OFFICIAL" = 0 ] && [ ! -d "$REPO" ]; then
    echo "error: --repo $REPO is not a folder (a checkout of xnh97/Bi-CMPStereo)" >&2; exit 2
fi
case "$SIZE" in *x*) H=${SIZE%x*}; W=${SIZE#*x} ;; *) echo "error: --size $SIZE: expected HxW" >&2; exit 2 ;; esac
mkdir -p "$OUTDIR" || exit 2
OUTDIR=$(cd "$OUTDIR" && pwd)
export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-/tmp}
LOG="$OUTDIR/gpu.log"
: >"$LOG"
say() { echo "$*" | tee -a "$LOG"; }
step() { say ""; say "== $* ($(date -u +%H:%M:%S))"; }
STATUS=0
declare -A RESULT

step "bicmp info"
"$BICMP" info 2>&1 | tee "$OUTDIR/info.txt" | tee -a "$LOG"
DEVICE_NAME=$(sed -n 's/^chosen adapter: //p' "$OUTDIR/info.txt" | head -1)

WEIGHTS="$OUTDIR/seeded.safetensors"
step "seeded weights (the golden cases' weights)"
"$BICMP" weights seeded --out "$WEIGHTS" 2>&1 | tee -a "$LOG" || exit 1

golden() { # name case kernels precision [extra run-tensors flags]
    local name=$1 case=$2 kernels=$3 precision=$4 t0 t1
    shift 4
    t0=$(date +%s.%N)
    # --check holds f32 runs to the golden bounds, f16 runs to the measured f16 ones.
    if "$BICMP" run-tensors --backend gpu --kernels "$kernels" --precision "$precision" "$@" \
        --weights "$WEIGHTS" --input "$HERE/tests/data/golden/$case.safetensors.zst" \
        --output "$OUTDIR/$name.safetensors" --check 2>&1 | tee "$OUTDIR/$name.txt" | tee -a "$LOG"; then
        RESULT[$name]="pass"
    else
        RESULT[$name]="FAIL"
        STATUS=1
    fi
    t1=$(date +%s.%N)
    RESULT[$name]="${RESULT[$name]} ($(awk "BEGIN{printf \"%.1f\", $t1 - $t0}") s)"
}
step "golden case 2 (80x144), portable kernels"
golden case2-portable case2 portable f32
step "golden case 2 (80x144), subgroup kernels"
# Subgroup kernels usable: auto picks them (software adapters), or a GPU class defaults to the
# tiled kernels "although it has subgroups" (bicmp info's wording).
if grep -Eq "kernels auto picks: *(subgroup|portable .*although it has subgroups)" "$OUTDIR/info.txt"; then
    golden case2-subgroup case2 subgroup f32
else
    RESULT[case2-subgroup]="not run (the adapter has no usable subgroups, see info.txt)"
fi
step "golden case 2 (80x144), f16, kernels auto"
if grep -Eq "precision f16: *available" "$OUTDIR/info.txt"; then
    golden case2-f16 case2 auto f16
else
    RESULT[case2-f16]="not run (the adapter has no SHADER_F16, see info.txt)"
fi
if [ "$SKIP_CASE3" = 0 ]; then
    step "golden case 3 (480x640), f32, kernels auto"
    golden case3-f32 case3 auto f32
fi

TUNE="$OUTDIR/tune.json"
if [ "$SKIP_TUNE" = 0 ]; then
    step "bicmp tune ${W}x${H} (every candidate configuration of every convolution shape; at most ${TUNE_LIMIT} s)"
    rm -f "$TUNE"
    timeout "$TUNE_LIMIT" "$BICMP" tune --size "${W}x${H}" --reps 3 --cache "$TUNE" 2>&1 \
        | tee "$OUTDIR/tune.txt" | tee -a "$LOG"
    [ -f "$TUNE" ] || say "no tuning cache written (timed out or failed): the benchmarks use the class defaults"
    if [ -f "$TUNE" ]; then
        # Case 2's own shapes (80x144) into the same cache (the entries above are kept), so that
        # the fidelity check runs the tuned configurations.
        step "bicmp tune 144x80 (golden case 2's shapes, added to the cache; at most ${TUNE_LIMIT} s)"
        timeout "$TUNE_LIMIT" "$BICMP" tune --size 144x80 --reps 1 --cache "$TUNE" 2>&1 \
            | tee "$OUTDIR/tune-case2.txt" | tee -a "$LOG"
        step "golden case 2 (80x144), kernels auto with the tuning cache"
        golden case2-tuned case2 auto f32 --tune-cache "$TUNE"
    fi
fi

step "bicmp bench model ${H}x${W}, f32, the adapter class's default configurations"
"$BICMP" bench model --backend gpu --precision f32 --height "$H" --width "$W" --reps "$REPS" \
    --no-tune-cache --json "$OUTDIR/bicmp-f32-defaults.json" 2>&1 | tee -a "$LOG" || STATUS=1
if [ -f "$TUNE" ]; then
    step "bicmp bench model ${H}x${W}, f32, tuned (bicmp tune's cache)"
    "$BICMP" bench model --backend gpu --precision f32 --height "$H" --width "$W" --reps "$REPS" \
        --tune-cache "$TUNE" --json "$OUTDIR/bicmp-f32.json" 2>&1 | tee -a "$LOG" || STATUS=1
else
    cp "$OUTDIR/bicmp-f32-defaults.json" "$OUTDIR/bicmp-f32.json"
fi
if [ "${RESULT[case2-f16]:-}" != "" ] && [[ "${RESULT[case2-f16]}" != "not run"* ]]; then
    step "bicmp bench model ${H}x${W}, f16 (f16 storage, f32 accumulation)"
    TUNE_ARG=(--no-tune-cache)
    [ -f "$TUNE" ] && TUNE_ARG=(--tune-cache "$TUNE")
    "$BICMP" bench model --backend gpu --precision f16 --height "$H" --width "$W" --reps "$REPS" \
        "${TUNE_ARG[@]}" --json "$OUTDIR/bicmp-f16.json" 2>&1 | tee -a "$LOG" || STATUS=1
fi

if [ "$SKIP_OFFICIAL" = 0 ]; then
    for prec in fp32-strict tf32 fp16-autocast; do
        if [ "$DEVICE" = cpu ] && [ "$prec" != fp32-strict ]; then continue; fi
        step "official forward ${H}x${W}, $prec on $DEVICE"
        "$PY" "$HERE/benches/official_forward.py" --repo "$REPO" --weights "$WEIGHTS" \
            --device "$DEVICE" --precision "$prec" --size "${H}x${W}" --reps "$REPS" \
            --json "$OUTDIR/official-$prec.json" 2>&1 | tee -a "$LOG" || STATUS=1
    done
fi

step "table"
"$PY" - "$OUTDIR" "$DEVICE_NAME" <<'EOF' | tee "$OUTDIR/table.md" | tee -a "$LOG"
import json, os, sys
out, device = sys.argv[1], sys.argv[2]
def load(name):
    p = os.path.join(out, name)
    return json.load(open(p)) if os.path.exists(p) else None
rows = [("bicmp f32", load("bicmp-f32.json")), ("bicmp f32, class defaults (untuned)", load("bicmp-f32-defaults.json")), ("bicmp f16", load("bicmp-f16.json"))]
rows += [(f"official {p}", load(f"official-{p}.json")) for p in ("fp32-strict", "tf32", "fp16-autocast")]
base = rows[3][1]["median_s"] if rows[3][1] else None
print(f"GPU: {device}")
print()
print("| run | median s | min s | peak memory MiB | vs official fp32-strict |")
print("|---|---:|---:|---:|---:|")
for name, r in rows:
    if r is None:
        print(f"| {name} | not run | | | |")
        continue
    mem = r.get("peak_memory_bytes") or r.get("peak_bytes")
    mem = f"{mem / 2**20:.0f}" if mem else ""
    ratio = f"{r['median_s'] / base:.2f}x" if base else ""
    print(f"| {name} | {r['median_s']:.4f} | {r.get('min_s', 0):.4f} | {mem} | {ratio} |")
EOF
say ""
say "fidelity (golden bounds, bicmp run-tensors --check):"
for k in case2-portable case2-subgroup case2-f16 case2-tuned case3-f32; do say "  $k: ${RESULT[$k]:-not run}"; done
say "outputs in $OUTDIR"
exit $STATUS
