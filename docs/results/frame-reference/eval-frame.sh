set -e
G=.venv/bin/gstcn
N="runs/rtf-s0/checkpoints/best.ckpt runs/rtf-s1/checkpoints/best.ckpt"
# the decision (prereg): block A and the US-101 validation
$G evaluate --checkpoint $N --samples 0 --no-cv --data runs/f-mona-east-a.npz --out runs/rtf-mona-a > runs/rtf-mona-a.txt
$G evaluate --checkpoint $N --samples 0 --no-cv --data runs/f-us101-lf.npz --split val --out runs/rtf-val > runs/rtf-val.txt
echo decision-done
