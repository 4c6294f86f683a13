# CS-LSTM-M's second seed under the recipe on today's default data (same data and flags as train.sh), alone
# with two threads on the 2-core AMD EPYC (its first 7 minutes beside eval-vlstm.sh; 34 min in all). CS-LSTM's seed 1 was not run.
export OMP_NUM_THREADS=2
.venv/bin/gstcn train --data runs/g-us101-lf.npz --extra-data runs/partial.npz runs/g-merge-no-east.npz --preset recipe \
  --keep-shared-ids runs/g-merge-no-east.npz --seed 1 --model cslstm-m --run runs/rtgb-cslstm-m-s1 > runs/rtgb-cslstm-m-s1.log 2>&1
