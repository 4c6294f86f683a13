# V-LSTM under the recipe on today's default data (same data and flags as train.sh), seeds 0 and 1,
# two side by side with one thread each on the 2-core AMD EPYC.
export OMP_NUM_THREADS=1
common="--data runs/g-us101-lf.npz --extra-data runs/partial.npz runs/g-merge-no-east.npz --preset recipe --keep-shared-ids runs/g-merge-no-east.npz"
G=.venv/bin/gstcn
$G train $common --seed 0 --model vlstm --run runs/rtgb-vlstm > runs/rtgb-vlstm.log 2>&1 &
$G train $common --seed 1 --model vlstm --run runs/rtgb-vlstm-s1 > runs/rtgb-vlstm-s1.log 2>&1 &
wait
