# The recipe's five seeds on the geometry-prepared data (runs/rtg-s0 .. s4) as one ensemble (--ensemble: the
# moment-matched Gaussian of the members' per-step Gaussians; the mixture rows score the members as a mixture)
set -e
C=$(for S in 0 1 2 3 4; do printf ' runs/rtg-s%s/checkpoints/best.ckpt' $S; done)
gstcn evaluate --checkpoint $C --ensemble --data runs/g-us101-lf.npz --no-cv --out runs/rtg-ens-us101 > runs/rtg-ens-us101.txt
gstcn evaluate --checkpoint $C --ensemble --data runs/g-cross-mona.npz --no-cv --out runs/rtg-ens-mona > runs/rtg-ens-mona.txt
# MONA-East's 20 files no rule was decided on (added 2026-12-24 with eval-mona-b.sh)
gstcn evaluate --checkpoint $C --ensemble --data runs/g-mona-east-b.npz --no-cv --out runs/rtg-ens-mona-b > runs/rtg-ens-mona-b.txt
