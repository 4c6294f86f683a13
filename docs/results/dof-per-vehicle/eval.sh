# The rule's decision (prereg.md): the recipe (rtg) and student-t-vehicle (rtv), seeds 0 and 1, on MONA-East's
# decision block and the 25 US-101 validation scenes; then, after the decision, the test sets. Writes
# runs/dpv-*.{json,txt}; `python scripts/report_summary.py runs/dpv-*.json` gives the rule's numbers.
set -e
G=.venv/bin/gstcn
C="runs/rtg-s0/checkpoints/best.ckpt runs/rtg-s1/checkpoints/best.ckpt runs/rtv-s0/checkpoints/best.ckpt runs/rtv-s1/checkpoints/best.ckpt"
if [ "$1" != "test" ]; then
  $G evaluate --checkpoint $C --samples 0 --no-cv --data runs/g-mona-east-a.npz --out runs/dpv-mona-a > runs/dpv-mona-a.txt
  $G evaluate --checkpoint $C --samples 0 --no-cv --data runs/g-us101-lf.npz --split val --out runs/dpv-val > runs/dpv-val.txt
  echo decision-done
else  # after the decision only
  $G evaluate --checkpoint $C --data runs/g-us101-lf.npz --out runs/dpv-us101 > runs/dpv-us101.txt
  $G evaluate --checkpoint $C --data runs/g-mona-east-b.npz --out runs/dpv-mona-b > runs/dpv-mona-b.txt
  echo test-done
fi
