# The five seeds with their learned tails (best.ckpt, before the recipe's last step), means only, on the same
# test sets as eval.sh: what the last step changed (summary-learned.txt, summary.py --learned). Seeds 0 and 1
# are runs/rtg-s0, -s1 as they are now (trained again on 2026-12-24 after a restart; the weights of the
# jitter-tilt record, not of docs/results/lane-geometry/'s five-seed record); 2-4 those of train.sh.
set -e
G=.venv/bin/gstcn
O=docs/results/calibrated-seeds
B=""
for S in 0 1 2 3 4; do B="$B runs/rtg-s$S/checkpoints/best.ckpt"; done
$G evaluate --checkpoint $B --data runs/g-us101-lf.npz --no-cv --samples 0 --out $O/learned-us101 > $O/learned-us101.txt 2>&1
$G evaluate --checkpoint $B --data runs/g-mona-east-b.npz --no-cv --samples 0 --out $O/learned-mona-b > $O/learned-mona-b.txt 2>&1
$G evaluate --checkpoint $B --data runs/g-cross-mona.npz --no-cv --samples 0 --out $O/learned-mona > $O/learned-mona.txt 2>&1
rm -f $O/learned-*-reliability.png
.venv/bin/python $O/summary.py --learned > $O/summary-learned.txt
echo done
