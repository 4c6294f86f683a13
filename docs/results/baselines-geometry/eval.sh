set -e
G=.venv/bin/gstcn
B="runs/rtgb-cslstm/checkpoints/best.ckpt runs/rtgb-cslstm-m/checkpoints/best.ckpt"
$G evaluate --checkpoint $B --data runs/g-us101-lf.npz --out runs/rtgb-us101 > runs/rtgb-us101.txt
$G evaluate --checkpoint $B --data runs/g-cross-mona.npz --out runs/rtgb-mona > runs/rtgb-mona.txt
echo done
