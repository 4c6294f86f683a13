# One baseline under the recipe on today's default data (the same data and flags as GSTCN's runs/rtg-sS):
#   bash docs/results/baselines-geometry/train.sh MODEL SEED RUN     (log in RUN.log)
# Threads are the caller's: OMP_NUM_THREADS=1 for two runs side by side on the 2-core AMD EPYC (README beside).
set -e
[ $# -eq 3 ] || { echo "usage: train.sh MODEL SEED RUN" >&2; exit 2; }
.venv/bin/gstcn train --data runs/g-us101-lf.npz --extra-data runs/partial.npz runs/g-merge-no-east.npz \
  --preset recipe --keep-shared-ids runs/g-merge-no-east.npz --model "$1" --seed "$2" --run "$3" > "$3.log" 2>&1
