set -e
G=.venv/bin/gstcn
B="runs/rtm-cslstm/checkpoints/best.ckpt runs/rtm-cslstm-s1/checkpoints/best.ckpt runs/rtm-cslstm-m/checkpoints/best.ckpt runs/rtm-cslstm-m-s1/checkpoints/best.ckpt runs/rtm-vlstm/checkpoints/best.ckpt runs/rtm-vlstm-s1/checkpoints/best.ckpt"
$G evaluate --checkpoint $B --data runs/g-us101-lf.npz --out runs/base-on-g-us101 > runs/base-on-g-us101.txt
$G evaluate --checkpoint $B --data runs/g-cross-mona.npz --out runs/base-on-g-mona > runs/base-on-g-mona.txt
echo done
