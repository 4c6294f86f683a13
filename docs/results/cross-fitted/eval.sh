# The recipe cross-fitted over the 18 US-101 crops (plan.md): the four fold runs scored as one predictor on all
# 590 windows, with the CVs, best of 5, by maneuver, and intervals over the 8 group blocks; then each fold's
# model on its own fold alone. Writes docs/results/cross-fitted/cf4*.{txt,json,csv}.
set -e
G=.venv/bin/gstcn
O=docs/results/cross-fitted
C="runs/cf4-0/checkpoints/best.ckpt runs/cf4-1/checkpoints/best.ckpt runs/cf4-2/checkpoints/best.ckpt runs/cf4-3/checkpoints/best.ckpt"
$G evaluate --checkpoint $C --data runs/g-us101-f4-0.npz --cross-fitted --bootstrap 1000 --by-maneuver --out $O/cf4 > $O/cf4.txt 2>&1
for k in 0 1 2 3; do
  $G evaluate --checkpoint runs/cf4-$k/checkpoints/best.ckpt --data runs/g-us101-f4-$k.npz --samples 0 --out $O/cf4-fold$k > $O/cf4-fold$k.txt 2>&1
done
rm -f $O/cf4-fold*-reliability.png
for k in 0 1 2 3; do cp runs/cf4-$k/config.json $O/cf4-$k-config.json; cp runs/cf4-$k/logs/version_0/metrics.csv $O/cf4-$k-metrics.csv; done
echo done
