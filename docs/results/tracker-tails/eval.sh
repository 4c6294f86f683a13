# The recipe's seeds 0 and 1 with the dof of the accepted rule (prereg.md), scored beside the same seeds
# uncalibrated on the test sets (the rule was decided on the decision sets by rule.py). The recipe's step:
# `gstcn calibrate --held-out` on the six fold runs' held-out windows (then runs/rtg-sS/calibrated.ckpt, scored on
# MONA-East); for US-101's test split the same fit without the windows of that split's traffic (--not-on), so
# its score is not of dof fitted on its own crops. Writes docs/results/tracker-tails/{calibrate-*,cal-*}.
# Since the jitter tilt joined the step (docs/results/jitter-tilt/), the dof alone are `--jitter-tilt 0`, written
# to runs/tracker-tails/dof-sS.ckpt (the committed outputs were made when this step wrote
# runs/rtg-sS/calibrated.ckpt, the name their rows carry; calibrated.ckpt is now the tilted recipe's).
set -e
G=.venv/bin/gstcn
O=docs/results/tracker-tails
H=""
for k in 0 1 2 3; do H="$H runs/cf4-$k/checkpoints/best.ckpt:runs/g-us101-f4-$k.npz"; done
for k in 0 1; do H="$H runs/mf2-$k/checkpoints/best.ckpt:runs/mf/g-merge-f2-$k.npz"; done
mkdir -p runs/cal-not-us101-test runs/tracker-tails
for S in 0 1; do
  $G calibrate --checkpoint runs/rtg-s$S/checkpoints/best.ckpt --held-out $H --jitter-tilt 0 \
    --out runs/tracker-tails/dof-s$S.ckpt > $O/calibrate-s$S.txt
  $G calibrate --checkpoint runs/rtg-s$S/checkpoints/best.ckpt --held-out $H --not-on runs/g-us101-lf.npz \
    --jitter-tilt 0 --out runs/cal-not-us101-test/rtg-s$S.ckpt > $O/calibrate-not-us101-test-s$S.txt
done
B0=runs/rtg-s0/checkpoints/best.ckpt; B1=runs/rtg-s1/checkpoints/best.ckpt
if [ "$1" != "--mona-done" ]; then  # (the MONA-East scores take most of the 10 minutes)
  $G evaluate --checkpoint $B0 runs/tracker-tails/dof-s0.ckpt $B1 runs/tracker-tails/dof-s1.ckpt --data runs/g-cross-mona.npz \
    --out $O/cal-mona > $O/cal-mona.txt 2>&1
  $G evaluate --checkpoint $B0 runs/tracker-tails/dof-s0.ckpt $B1 runs/tracker-tails/dof-s1.ckpt --data runs/g-mona-east-b.npz \
    --bootstrap 1000 --out $O/cal-mona-b > $O/cal-mona-b.txt 2>&1
fi
$G evaluate --checkpoint $B0 runs/cal-not-us101-test/rtg-s0.ckpt $B1 runs/cal-not-us101-test/rtg-s1.ckpt \
  --data runs/g-us101-lf.npz --bootstrap 1000 --out $O/cal-us101 > $O/cal-us101.txt 2>&1
rm -f $O/cal-*-reliability.png
for k in 0 1; do cp runs/mf2-$k/config.json $O/mf2-$k-config.json; cp runs/mf2-$k/logs/version_0/metrics.csv $O/mf2-$k-metrics.csv; done
echo done
