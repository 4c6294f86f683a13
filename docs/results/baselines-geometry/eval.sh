# Baseline checkpoints scored on the test sets:
#   [SETS="us101 mona mona-b"] bash docs/results/baselines-geometry/eval.sh NAME CHECKPOINT...
# us101: the US-101 leak-free test split; mona: all of MONA-East; mona-b: its other 20 files, the part no rule
# ever read (runs/g-mona-east-b.npz). Writes runs/NAME-SET.* for each set of SETS (default all three).
set -e
[ $# -ge 2 ] || { echo "usage: [SETS=...] eval.sh NAME CHECKPOINT..." >&2; exit 2; }
name=$1; shift
for set in ${SETS:-us101 mona mona-b}; do
  case $set in
    us101) data=runs/g-us101-lf.npz ;;
    mona) data=runs/g-cross-mona.npz ;;
    mona-b) data=runs/g-mona-east-b.npz ;;
    *) echo "eval.sh: unknown set $set (us101, mona, mona-b)" >&2; exit 2 ;;
  esac
  .venv/bin/gstcn evaluate --checkpoint "$@" --data $data --out runs/$name-$set > runs/$name-$set.txt
done
