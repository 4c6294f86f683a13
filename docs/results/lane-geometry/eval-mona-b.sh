# The recipe's five seeds (rtg) and CV on MONA-East's other 20 files (runs/g-mona-east-b.npz): the part of the
# unseen site that no rule ever read (the decision block is its first 10 files, runs/g-mona-east-a.npz).
# Writes runs/rtg5-mona-b.*; the baselines' counterpart is docs/results/baselines-geometry/eval.sh.
set -e
.venv/bin/gstcn evaluate --checkpoint runs/rtg-s{0,1,2,3,4}/checkpoints/best.ckpt --data runs/g-mona-east-b.npz \
  --out runs/rtg5-mona-b > runs/rtg5-mona-b.txt
