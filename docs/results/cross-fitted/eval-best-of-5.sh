# The recipe's four fold runs cross-fitted again, with the best of 5's intervals (added to --bootstrap on
# 2026-12-25: its RMSE and its ratio over each CV's means, paired): docs/results/cross-fitted/cf4-bok.*
set -e
C="runs/cf4-0/checkpoints/best.ckpt runs/cf4-1/checkpoints/best.ckpt runs/cf4-2/checkpoints/best.ckpt runs/cf4-3/checkpoints/best.ckpt"
.venv/bin/gstcn evaluate --checkpoint $C --data runs/g-us101-f4-0.npz --cross-fitted --bootstrap 1000 \
  --out docs/results/cross-fitted/cf4-bok > docs/results/cross-fitted/cf4-bok.txt 2>&1
rm -f docs/results/cross-fitted/cf4-bok-reliability.png
