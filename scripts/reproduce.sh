#!/usr/bin/env bash
# The commands that produced the shipped agents, recordings, perturbations and the numbers in the
# closing notes. Each step is resumable (rerun the script after an interruption).
set -euo pipefail
cd "$(dirname "$0")/.."
A=${AGENT:-highway-pilotnet}
EPS=${EPS:-2}

# agents (BC + DART + DAgger) and their model cards; the flags are those in each card and config.json
case $A in
  merge-pilotnet)     EXTRA="--dagger-iters 6 --dagger-noise-from 99" ;;
  racetrack-pilotnet) EXTRA="--speed-features 32 --expert-heading-time 0.5 --expert-lateral-time 1.5
                       --expert-pursuit-time 0.5 --expert-max-lateral-acc 2.5 --expert-curve-decel 1.5
                       --expert-leader-range 60 --clean-episodes 20 --noisy-episodes 60 --dagger-iters 5
                       --dagger-episodes 15 --dagger-noise-from 99 --ema 0.999 --select-episodes 30" ;;
  *)                  EXTRA="" ;;
esac
# shellcheck disable=SC2086
[ -f agents/$A/model.safetensors ] || uniada-sim train --scenario "${A%%-*}" --arch "${A##*-}" --out agents/$A \
    --expert-lane-changes false $EXTRA
uniada-sim drive --agent $A --episodes 50 --card

# the victim's own driving, recorded losslessly (seeds 60000.., unseen in training and evaluation)
[ -f recordings/$A.h5 ] || uniada-sim drive --agent $A --episodes 3 --seed 60000 --conditions clean \
    --record recordings/$A.h5

# universal perturbations from the first 60 frames of episode 0, default settings (preset "authors":
# the UniAda authors' convention, gradients w.r.t. [0, 1] images, lr 2/255, lr_grad 0.4)
case $A in
  highway-pilotnet) SHIP="uniada:1,2,5,8 uniequal:1,2,5,8 deepmaneuver:1,2,5,8" ;;
  *)                SHIP="uniada:2,8 uniequal:2,8" ;;
esac
for spec in $SHIP; do
  m=${spec%%:*} list=${spec#*:}
  for eps in ${list//,/ }; do
    f=perturbations/$A-$m-eps$eps.npz
    [ -f "$f" ] || uniada-sim attack --agent $A --recording recordings/$A.h5 --method $m --eps $eps \
        --out "$f" --plot runs/attack/$A-$m-eps$eps.png
  done
done

# the paper's table read literally (gradients w.r.t. [0, 255] images), kept for comparison: its AWS
# weights stay at 0.5 and most of it rounds away (CHANGELOG.md)
f=perturbations/$A-uniada-paper-table-eps$EPS.npz
[ -f "$f" ] || uniada-sim attack --agent $A --recording recordings/$A.h5 --method uniada --eps $EPS \
    --preset paper-table --out "$f" --plot runs/attack/$A-uniada-paper-table-eps$EPS.png

# offline tables (all methods x 5 runs)
uniada-sim offline --agent $A --recording recordings/$A.h5 --methods all --runs 5 --eps $EPS \
    --out runs/offline/$A-eps$EPS

# closed loop
uniada-sim compare --agent $A --conditions uniada,uniequal,fgsm-online,noise --eps $EPS --episodes 50
