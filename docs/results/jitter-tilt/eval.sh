# The recipe's seeds 0 and 1 calibrated with the accepted rule's jitter tilt (prereg.md; `gstcn calibrate
# --held-out`'s default since), scored beside the same seeds with the dof alone (`--jitter-tilt 0`, the
# recipe's last step before) on the test sets; the rule was decided on the decision sets by rule.py. For
# US-101's test split both fits leave out the windows of that split's traffic (--not-on), as in
# docs/results/tracker-tails/eval.sh. Writes docs/results/jitter-tilt/{calibrate-*,cal-*}; about 12 minutes
# on the 2-core CPU.
set -e
G=.venv/bin/gstcn
O=docs/results/jitter-tilt
R=runs/jitter-tilt
H=""
for k in 0 1 2 3; do H="$H runs/cf4-$k/checkpoints/best.ckpt:runs/g-us101-f4-$k.npz"; done
for k in 0 1; do H="$H runs/mf2-$k/checkpoints/best.ckpt:runs/mf/g-merge-f2-$k.npz"; done
mkdir -p $R
for S in 0 1; do
  B=runs/rtg-s$S/checkpoints/best.ckpt
  $G calibrate --checkpoint $B --held-out $H --out runs/rtg-s$S/calibrated.ckpt > $O/calibrate-s$S.txt
  $G calibrate --checkpoint $B --held-out $H --jitter-tilt 0 --out $R/dof-s$S.ckpt > /dev/null
  $G calibrate --checkpoint $B --held-out $H --not-on runs/g-us101-lf.npz --out $R/tilt-not-us101-test-s$S.ckpt \
    > $O/calibrate-not-us101-test-s$S.txt
  $G calibrate --checkpoint $B --held-out $H --not-on runs/g-us101-lf.npz --jitter-tilt 0 \
    --out $R/dof-not-us101-test-s$S.ckpt > /dev/null
done
$G evaluate --checkpoint $R/dof-not-us101-test-s0.ckpt $R/tilt-not-us101-test-s0.ckpt $R/dof-not-us101-test-s1.ckpt \
  $R/tilt-not-us101-test-s1.ckpt --data runs/g-us101-lf.npz --bootstrap 1000 --out $O/cal-us101 > $O/cal-us101.txt 2>&1
$G evaluate --checkpoint $R/dof-s0.ckpt runs/rtg-s0/calibrated.ckpt $R/dof-s1.ckpt runs/rtg-s1/calibrated.ckpt \
  --data runs/g-mona-east-b.npz --bootstrap 1000 --out $O/cal-mona-b > $O/cal-mona-b.txt 2>&1
$G evaluate --checkpoint $R/dof-s0.ckpt runs/rtg-s0/calibrated.ckpt $R/dof-s1.ckpt runs/rtg-s1/calibrated.ckpt \
  --data runs/g-cross-mona.npz --out $O/cal-mona > $O/cal-mona.txt 2>&1
rm -f $O/cal-*-reliability.png
echo done
