# Bootstrap intervals (gstcn evaluate --bootstrap) of the recipe's seeds 0 and 1 (runs/rtg-sS: trained by the
# command in docs/results/dof-per-vehicle/prereg.md, the recipe with MONA-Merge) on every set the rules of
# issue 12 were decided or checked on, and how much independent traffic each set holds (gstcn summary).
# Files written here: SET.{txt,json,csv}, SET-intervals.csv, SET-calibration*.csv, summary-DATA.txt.
set -e
G=.venv/bin/gstcn
C="runs/rtg-s0/checkpoints/best.ckpt runs/rtg-s1/checkpoints/best.ckpt"
O=docs/results/intervals
$G evaluate --checkpoint $C --data runs/g-us101-lf.npz --split val --samples 0 --bootstrap 1000 --out $O/us101-val > $O/us101-val.txt 2>&1
$G evaluate --checkpoint $C --data runs/g-us101-lf.npz --samples 0 --bootstrap 1000 --out $O/us101-test > $O/us101-test.txt 2>&1
$G evaluate --checkpoint $C --data runs/g-mona-east-a.npz --samples 0 --bootstrap 1000 --out $O/mona-east-a > $O/mona-east-a.txt 2>&1
$G evaluate --checkpoint $C --data runs/g-mona-east-b.npz --samples 0 --bootstrap 1000 --out $O/mona-east-b > $O/mona-east-b.txt 2>&1
rm -f $O/*-reliability.png  # the figures are those of the runs' own folders; not needed for the intervals
for f in g-us101-lf g-mona-east-a g-mona-east-b partial; do $G summary runs/$f.npz > $O/summary-$f.txt; done
echo done
