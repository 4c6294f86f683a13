# The baselines under the recipe on today's default data (the same data and flags as GSTCN's runs/rtg-sS),
# two side by side with one thread each on the 2-core AMD EPYC. V-LSTM: train-seeds.sh; CS-LSTM-M seed 1: train-cslstm-m-s1.sh.
export OMP_NUM_THREADS=1
common="--data runs/g-us101-lf.npz --extra-data runs/partial.npz runs/g-merge-no-east.npz --preset recipe --keep-shared-ids runs/g-merge-no-east.npz --seed 0"
.venv/bin/gstcn train $common --model cslstm-m --run runs/rtgb-cslstm-m > runs/rtgb-cslstm-m.log 2>&1 &
.venv/bin/gstcn train $common --model cslstm --run runs/rtgb-cslstm > runs/rtgb-cslstm.log 2>&1 &
wait
