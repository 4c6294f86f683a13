set -e
G=.venv/bin/gstcn
N="runs/rtg-s0/checkpoints/best.ckpt runs/rtg-s1/checkpoints/best.ckpt"
R="runs/rtm-s0/checkpoints/best.ckpt runs/rtm-s1/checkpoints/best.ckpt"
# the decision (prereg): block A and the US-101 validation
$G evaluate --checkpoint $N --samples 0 --no-cv --data runs/g-mona-east-a.npz --out runs/rtg-mona-a > runs/rtg-mona-a.txt
$G evaluate --checkpoint $N --samples 0 --no-cv --data runs/g-us101-lf.npz --split val --out runs/rtg-val > runs/rtg-val.txt
echo decision-done
