set -e
G=.venv/bin/gstcn
N="runs/rtf-s0/checkpoints/best.ckpt runs/rtf-s1/checkpoints/best.ckpt"
R="runs/rtg-s0/checkpoints/best.ckpt runs/rtg-s1/checkpoints/best.ckpt"
$G evaluate --checkpoint $N --data runs/f-us101-lf.npz --out runs/rtf-us101 > runs/rtf-us101.txt &
$G evaluate --checkpoint $N --samples 0 --no-cv --data runs/f-mona-east-b.npz --out runs/rtf-mona-b > runs/rtf-mona-b.txt
wait
$G evaluate --checkpoint $N --no-cv --by-history --data runs/f-cross-mona.npz --out runs/rtf-mona > runs/rtf-mona.txt &
# the models trained in the longest lane's frame on the new frame's test sets: what correcting the test scenes does
$G evaluate --checkpoint $R --samples 0 --no-cv --data runs/f-us101-lf.npz --out runs/rtg-on-f-us101 > runs/rtg-on-f-us101.txt
$G evaluate --checkpoint $R --samples 0 --no-cv --data runs/f-mona-east-b.npz --out runs/rtg-on-f-mona-b > runs/rtg-on-f-mona-b.txt
wait
$G evaluate --checkpoint $R --samples 0 --no-cv --data runs/f-cross-mona.npz --out runs/rtg-on-f-mona > runs/rtg-on-f-mona.txt
echo record-done
