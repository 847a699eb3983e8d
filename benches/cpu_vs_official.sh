#!/usr/bin/env bash
# bicmp's CPU backend against the official PyTorch code on the CPU, in one run (issue 16).
#
#   benches/cpu_vs_official.sh --bicmp PATH/bicmp --repo PATH/Bi-CMPStereo --python PATH/python
#                              [--size HxW] [--threads N] [--rounds 3] [--reps 3] [--out DIR]
#                              [--any-torch]
#
# Each of the paths may also come from the environment: BICMP, OFFICIAL_REPO, OFFICIAL_PYTHON
# (an argument wins). --python is an interpreter with torch (the official code pins 2.0.0; any
# other version is refused unless --any-torch), einops, numpy and safetensors, e.g. a venv's
# bin/python. --repo is a checkout of github.com/xnh97/Bi-CMPStereo, read in place.
#
# Both sides run the same seeded weights (`bicmp weights seeded`, written once under --out),
# the same size (default 480x640) and the same CPU threads (default: every core), alternating
# for --rounds rounds: `benches/official_forward.py --device cpu` then `bicmp bench model
# --backend cpu`, each --reps timed forward passes after one warm-up. Printed: each round's
# medians, then the median over all timed passes of each side, the peak RSS of each (the
# largest over the rounds: the whole process, weights and Python included), and the ratios
# bicmp / official. Everything is written under --out (default ./cpu-vs-official-out):
# the JSON of every run and summary.txt.
set -u -o pipefail

die() { echo "error: $*" >&2; exit 2; }

BICMP=${BICMP:-} REPO=${OFFICIAL_REPO:-} PY=${OFFICIAL_PYTHON:-}
SIZE=480x640 THREADS="" ROUNDS=3 REPS=3 OUTDIR=cpu-vs-official-out ANY_TORCH=0
while [ $# -gt 0 ]; do
    case "$1" in
        --bicmp|--repo|--python|--size|--threads|--rounds|--reps|--out)
            [ $# -ge 2 ] || die "$1 needs a value"
            case "$1" in
                --bicmp) BICMP=$2 ;; --repo) REPO=$2 ;; --python) PY=$2 ;;
                --size) SIZE=$2 ;; --threads) THREADS=$2 ;; --rounds) ROUNDS=$2 ;;
                --reps) REPS=$2 ;; --out) OUTDIR=$2 ;;
            esac
            shift 2 ;;
        --any-torch) ANY_TORCH=1; shift ;;
        -h|--help) sed -n '2,22p' "$0"; exit 0 ;;
        *) die "unknown argument $1 (see --help)" ;;
    esac
done

HERE=$(cd "$(dirname "$0")/.." && pwd)
[ -n "$BICMP" ] || die "no bicmp binary: give --bicmp PATH (or BICMP)"
[ -n "$REPO" ] || die "no official checkout: give --repo PATH (or OFFICIAL_REPO)"
[ -n "$PY" ] || die "no Python with torch: give --python PATH (or OFFICIAL_PYTHON)"
[ -x "$BICMP" ] && [ -f "$BICMP" ] || die "--bicmp $BICMP is not an executable file"
MODEL=src/components/model/event_frame_stereo_houglass.py
[ -f "$REPO/$MODEL" ] || die "--repo $REPO is not a Bi-CMPStereo checkout (no $MODEL)"
command -v "$PY" >/dev/null 2>&1 || die "--python $PY is not an executable"
TORCH=$("$PY" -c 'import torch, einops, numpy, safetensors; print(torch.__version__)' 2>/dev/null) ||
    die "--python $PY cannot import torch, einops, numpy and safetensors (pip install torch==2.0.0 einops numpy safetensors)"
case "$TORCH" in
    2.0.0*) ;;
    *) [ "$ANY_TORCH" = 1 ] || die "--python $PY has torch $TORCH; the official code pins 2.0.0 (--any-torch to run anyway)" ;;
esac
case "$SIZE" in
    *x*) H=${SIZE%x*}; W=${SIZE#*x} ;;
    *) die "--size $SIZE: expected HxW, e.g. 480x640" ;;
esac
isnum() { case "$1" in ''|*[!0-9]*) return 1 ;; *) [ "$1" -gt 0 ] ;; esac; }
isnum "$H" && isnum "$W" && [ $((H % 16)) = 0 ] && [ $((W % 16)) = 0 ] ||
    die "--size $SIZE: height and width must be positive multiples of 16"
[ -n "$THREADS" ] || THREADS=$(nproc 2>/dev/null || getconf _NPROCESSORS_ONLN)
isnum "$THREADS" || die "--threads $THREADS: expected a positive integer"
isnum "$ROUNDS" || die "--rounds $ROUNDS: expected a positive integer"
isnum "$REPS" || die "--reps $REPS: expected a positive integer"
mkdir -p "$OUTDIR" || die "cannot create --out $OUTDIR"
OUTDIR=$(cd "$OUTDIR" && pwd)
export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-/tmp}

WEIGHTS=$OUTDIR/seeded.safetensors
"$BICMP" weights seeded --out "$WEIGHTS" >/dev/null || die "bicmp weights seeded --out $WEIGHTS failed"

# Run a command, recording its peak RSS (bytes) in $OUTDIR/$1.rss (getrusage of the child).
with_rss() {
    local tag=$1; shift
    "$PY" - "$OUTDIR/$tag.rss" "$@" <<'EOF'
import resource, subprocess, sys
rc = subprocess.call(sys.argv[2:])
with open(sys.argv[1], "w") as f:
    f.write(str(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024))
sys.exit(rc)
EOF
}

echo "cpu vs official: ${H}x${W}, $THREADS threads, $ROUNDS rounds of $REPS timed passes; torch $TORCH; $(uname -m), $(grep -m1 'model name' /proc/cpuinfo 2>/dev/null | cut -d: -f2- | sed 's/^ *//')"
for r in $(seq 1 "$ROUNDS"); do
    with_rss "official_$r" "$PY" "$HERE/benches/official_forward.py" --repo "$REPO" --weights "$WEIGHTS" \
        --device cpu --size "${H}x${W}" --reps "$REPS" --warmup 1 --threads "$THREADS" \
        --json "$OUTDIR/official_$r.json" >"$OUTDIR/official_$r.log" 2>&1 ||
        die "round $r: the official forward failed (see $OUTDIR/official_$r.log): $(tail -n1 "$OUTDIR/official_$r.log")"
    with_rss "bicmp_$r" "$BICMP" --threads "$THREADS" bench model --backend cpu --weights "$WEIGHTS" \
        --height "$H" --width "$W" --reps "$REPS" --json "$OUTDIR/bicmp_$r.json" >"$OUTDIR/bicmp_$r.log" 2>&1 ||
        die "round $r: bicmp bench model failed (see $OUTDIR/bicmp_$r.log): $(tail -n1 "$OUTDIR/bicmp_$r.log")"
done

"$PY" - "$OUTDIR" "$ROUNDS" <<'EOF' | tee "$OUTDIR/summary.txt"
import json, statistics, sys
out, rounds = sys.argv[1], int(sys.argv[2])
def load(side):
    runs = []
    for r in range(1, rounds + 1):
        j = json.load(open(f"{out}/{side}_{r}.json"))
        rss = int(open(f"{out}/{side}_{r}.rss").read())
        runs.append((j, rss))
    return runs
off, bic = load("official"), load("bicmp")
for r in range(rounds):
    print(f"round {r + 1}: official median {off[r][0]['median_s']:.3f} s, bicmp median {bic[r][0]['median_s']:.3f} s")
def summary(runs):
    times = [t for j, _ in runs for t in j["times_s"]]
    return statistics.median(times), max(rss for _, rss in runs), len(times)
(mo, ro, no), (mb, rb, nb) = summary(off), summary(bic)
gib = 2**30
print(f"official ({off[0][0]['device']}, torch {off[0][0]['torch']}): median {mo:.3f} s over {no} passes, peak RSS {ro / gib:.2f} GiB")
print(f"bicmp    ({bic[0][0]['device']}):  median {mb:.3f} s over {nb} passes, peak RSS {rb / gib:.2f} GiB")
print(f"ratio bicmp / official: time {mb / mo:.2f}x, peak RSS {rb / ro:.2f}x")
EOF
