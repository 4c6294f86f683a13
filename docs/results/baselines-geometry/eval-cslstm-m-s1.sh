# CS-LSTM-M's seed 1 (train-cslstm-m-s1.sh) scored as eval.sh scores seed 0
set -e
G=.venv/bin/gstcn
B=runs/rtgb-cslstm-m-s1/checkpoints/best.ckpt
$G evaluate --checkpoint $B --data runs/g-us101-lf.npz --out runs/rtgb-cslstm-m-s1-us101 > runs/rtgb-cslstm-m-s1-us101.txt
$G evaluate --checkpoint $B --data runs/g-cross-mona.npz --out runs/rtgb-cslstm-m-s1-mona > runs/rtgb-cslstm-m-s1-mona.txt
