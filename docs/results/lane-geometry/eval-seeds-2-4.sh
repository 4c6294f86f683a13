# seeds 2-4 of the recipe on the geometry-prepared data, scored as seeds 0 and 1 were (eval-geometry-record.sh)
set -e
for S in 2 3 4; do
  gstcn evaluate --checkpoint runs/rtg-s$S/checkpoints/best.ckpt --data runs/g-us101-lf.npz --no-cv --out runs/rtg$S-us101
  gstcn evaluate --checkpoint runs/rtg-s$S/checkpoints/best.ckpt --data runs/g-cross-mona.npz --no-cv --by-history \
    --out runs/rtg$S-mona
done
python docs/results/lane-geometry/five_seeds.py > docs/results/lane-geometry/five-seeds.txt
