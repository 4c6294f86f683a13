# The recipe's seeds 2-4 trained again on today's data (the five-seed runs of docs/results/lane-geometry/
# were not kept), the same command as seeds 0 and 1 (docs/results/lane-geometry/prereg.md): two side by
# side, then the third, each with OMP_NUM_THREADS=1, on the 2-core CPU (15-16 min each, the pair as the
# third alone).
set -e
G=.venv/bin/gstcn
train() {
  OMP_NUM_THREADS=1 $G train --data runs/g-us101-lf.npz --extra-data runs/partial.npz runs/g-merge-no-east.npz \
    --preset recipe --keep-shared-ids runs/g-merge-no-east.npz --seed $1 --run runs/rtg-s$1 > runs/rtg-s$1.log 2>&1
}
train 2 & train 3 & wait
train 4
echo done
