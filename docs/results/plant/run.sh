#!/bin/sh
# The committed plant study (docs/plant.md): the paper's vehicle, position mode (hover at the
# origin from Haar-random attitudes, ||Omega(0)|| uniform on [0, 20] rad/s), 15 N rotor limit,
# rotor lag tau = 20 ms; per-rotor clip vs prioritized mixing, with and without a +-20 %
# per-sample mass / inertia mismatch.  Run from the repository root:  sh docs/results/plant/run.sh
set -e
OUT=docs/results/plant
COMMON="--mode position --samples 4096 --t-final 5 --dt 5e-3 --seed 0 --chunk-size 1024 --motor-limit 15 --no-progress --no-plots"
run() {
  name=$1; shift
  case " ${ONLY:-$name} " in *" $name "*) ;; *) return 0 ;; esac
  echo "== $name: $* ($(date -u +%H:%M:%S); $(uptime | sed 's/.*load/load/'))" | tee -a $OUT/log.txt
  start=$(date +%s)
  nice -n 10 ${GEOQUAD:-geoquad} basin $COMMON "$@" --overwrite --out $OUT/$name > $OUT/$name.out 2>&1
  end=$(date +%s)
  echo "   $name: $((end - start)) s wall ($(uptime | sed 's/.*load/load/'))" | tee -a $OUT/log.txt
}
run instant_clip
run lag_clip --rotor-tau 0.02
run lag_prioritized --rotor-tau 0.02 --mixer prioritized
run lag_clip_mismatch --rotor-tau 0.02 --plant-mass-spread 0.2 --plant-inertia-spread 0.2 --plant-seed 1
run lag_prioritized_mismatch --rotor-tau 0.02 --mixer prioritized --plant-mass-spread 0.2 --plant-inertia-spread 0.2 --plant-seed 1
# the same with x_tol widened past the hover offset of a 20 % mass error, 0.2 m g / kx = 0.123 m (docs/basins.md)
MIS="--rotor-tau 0.02 --plant-mass-spread 0.2 --plant-inertia-spread 0.2 --plant-seed 1 --x-tol 0.15"
run lag_clip_mismatch_xtol $MIS
run lag_prioritized_mismatch_xtol $MIS --mixer prioritized
# attitude mode (R_d = I, hover thrust; no position loop, so no FELL class): the moments alone
COMMON="--mode attitude --samples 4096 --t-final 5 --dt 5e-3 --seed 0 --chunk-size 1024 --motor-limit 15 --no-progress --no-plots"
run att_lag_clip --rotor-tau 0.02
run att_lag_prioritized --rotor-tau 0.02 --mixer prioritized
