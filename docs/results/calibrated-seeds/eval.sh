# The recipe's seeds 2-4 (train.sh) given the recipe's last step, as seeds 0 and 1 were
# (docs/results/jitter-tilt/eval.sh): `gstcn calibrate --held-out` on the six fold runs' held-out windows
# (the tails refitted and the jitter tilt; for the US-101 test split fitted without that split's traffic,
# --not-on), then scored on the test sets with gstcn evaluate (best of 5 sampled trajectories too).
# Afterwards `python docs/results/calibrated-seeds/summary.py` prints all five seeds (summary.txt).
# About 20 minutes on the 2-core CPU.
set -e
G=.venv/bin/gstcn
O=docs/results/calibrated-seeds
R=runs/jitter-tilt
H=""
for k in 0 1 2 3; do H="$H runs/cf4-$k/checkpoints/best.ckpt:runs/g-us101-f4-$k.npz"; done
for k in 0 1; do H="$H runs/mf2-$k/checkpoints/best.ckpt:runs/mf/g-merge-f2-$k.npz"; done
mkdir -p $R
C=""; N=""
for S in 2 3 4; do
  B=runs/rtg-s$S/checkpoints/best.ckpt
  $G calibrate --checkpoint $B --held-out $H --out runs/rtg-s$S/calibrated.ckpt > $O/calibrate-s$S.txt
  $G calibrate --checkpoint $B --held-out $H --not-on runs/g-us101-lf.npz --out $R/tilt-not-us101-test-s$S.ckpt \
    > $O/calibrate-not-us101-test-s$S.txt
  C="$C runs/rtg-s$S/calibrated.ckpt"; N="$N $R/tilt-not-us101-test-s$S.ckpt"
done
$G evaluate --checkpoint $N --data runs/g-us101-lf.npz --no-cv --out $O/cal-us101 > $O/cal-us101.txt 2>&1
$G evaluate --checkpoint $C --data runs/g-mona-east-b.npz --no-cv --out $O/cal-mona-b > $O/cal-mona-b.txt 2>&1
$G evaluate --checkpoint $C --data runs/g-cross-mona.npz --no-cv --out $O/cal-mona > $O/cal-mona.txt 2>&1
rm -f $O/cal-*-reliability.png
.venv/bin/python $O/summary.py > $O/summary.txt
echo done
