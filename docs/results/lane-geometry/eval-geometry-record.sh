set -e
G=.venv/bin/gstcn
N="runs/rtg-s0/checkpoints/best.ckpt runs/rtg-s1/checkpoints/best.ckpt"
R="runs/rtm-s0/checkpoints/best.ckpt runs/rtm-s1/checkpoints/best.ckpt"
$G evaluate --checkpoint $N --data runs/g-us101-lf.npz --out runs/rtg-us101 > runs/rtg-us101.txt &
$G evaluate --checkpoint $N --samples 0 --no-cv --data runs/g-mona-east-b.npz --out runs/rtg-mona-b > runs/rtg-mona-b.txt
wait
$G evaluate --checkpoint $N --no-cv --by-history --data runs/g-cross-mona.npz --out runs/rtg-mona > runs/rtg-mona.txt &
# the recipe's own models on the geometry-prepared test sets: what the data change alone does
$G evaluate --checkpoint $R --samples 0 --no-cv --data runs/g-us101-lf.npz --out runs/rtm-on-g-us101 > runs/rtm-on-g-us101.txt
$G evaluate --checkpoint $R --samples 0 --no-cv --data runs/g-mona-east-b.npz --out runs/rtm-on-g-mona-b > runs/rtm-on-g-mona-b.txt
wait
$G evaluate --checkpoint $R --samples 0 --no-cv --data runs/g-cross-mona.npz --out runs/rtm-on-g-mona > runs/rtm-on-g-mona.txt
echo record-done
