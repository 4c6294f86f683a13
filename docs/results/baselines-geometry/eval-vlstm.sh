# V-LSTM's two seeds (train-seeds.sh) scored as eval.sh scores the CS-LSTMs
set -e
export OMP_NUM_THREADS=1
G=.venv/bin/gstcn
B="runs/rtgb-vlstm/checkpoints/best.ckpt runs/rtgb-vlstm-s1/checkpoints/best.ckpt"
$G evaluate --checkpoint $B --data runs/g-us101-lf.npz --out runs/rtgb-vlstm-us101 > runs/rtgb-vlstm-us101.txt
$G evaluate --checkpoint $B --data runs/g-cross-mona.npz --out runs/rtgb-vlstm-mona > runs/rtgb-vlstm-mona.txt
echo done
