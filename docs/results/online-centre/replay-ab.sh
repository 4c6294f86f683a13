# The online predictor's eager scene mode before and after GSTCN.centre_stage (commit b62b3eb), on the
# replay of README's Online prediction: the code before it checked out in /tmp/old-online
# (git worktree add /tmp/old-online b62b3eb~1), the two alternating, three runs each, nothing else running.
# Writes replay-{old,new}-{1,2,3}.json beside this file.
cd "$(dirname "$0")/../../.."
F=../shared/data/ngsim-us101-commonroad/USA_US101-24_1_T-1.xml
C=runs/rtg-s0/checkpoints/best.ckpt
for i in 1 2 3; do
  for v in old new; do
    if [ $v = old ]; then P=/tmp/old-online/src; else P=$PWD/src; fi
    PYTHONPATH=$P .venv/bin/python -m gstcn.cli replay $F --checkpoint $C --seconds 60 \
      > docs/results/online-centre/replay-$v-$i.json
  done
done
