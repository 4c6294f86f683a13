# What the jitter tilt costs a deployed path: gstcn bench infer at 120 vehicles, eager and fused, the recipe's
# seed 0 uncalibrated (best.ckpt) and calibrated with the tilt (calibrated.ckpt), alternating, two runs each
# (about 11 minutes on the 2-core CPU; run nothing beside it). Writes docs/results/jitter-tilt/bench-*.txt.
set -e
O=docs/results/jitter-tilt
for k in 1 2; do
  for c in best calibrated; do
    ck=runs/rtg-s0/checkpoints/best.ckpt; [ $c = calibrated ] && ck=runs/rtg-s0/calibrated.ckpt
    .venv/bin/gstcn bench infer --checkpoint $ck --vehicles 120 --backends eager fused --repeats 300 > $O/bench-$c-$k.txt 2>&1
  done
done
grep -h "fastest path" $O/bench-*.txt
