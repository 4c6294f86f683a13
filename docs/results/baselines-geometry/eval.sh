# Baseline checkpoints scored on the US-101 leak-free test split and all of MONA-East:
#   bash docs/results/baselines-geometry/eval.sh NAME CHECKPOINT...   (writes runs/NAME-us101.* and runs/NAME-mona.*)
set -e
[ $# -ge 2 ] || { echo "usage: eval.sh NAME CHECKPOINT..." >&2; exit 2; }
name=$1; shift
.venv/bin/gstcn evaluate --checkpoint "$@" --data runs/g-us101-lf.npz --out runs/$name-us101 > runs/$name-us101.txt
.venv/bin/gstcn evaluate --checkpoint "$@" --data runs/g-cross-mona.npz --out runs/$name-mona > runs/$name-mona.txt
