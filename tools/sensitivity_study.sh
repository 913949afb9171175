#!/usr/bin/env bash
# The sensitivity study of docs/REPRODUCTION.md: the paper's task at delta_est = 2,
# one sweep per unstated choice, RUNS runs (seeds 0..RUNS-1) per value.
#   tools/sensitivity_study.sh OUT [RUNS] [extra sweep flags, e.g. --jobs 2]
set -euo pipefail
out=${1:?usage: tools/sensitivity_study.sh OUT [RUNS] [sweep flags]}
runs=${2:-20}
shift $(( $# >= 2 ? 2 : 1 ))
here=$(cd "$(dirname "$0")/.." && pwd)
evtele=${EVTELE:-evtele}
sweep() {  # name, then --param/--values pairs
  local name=$1; shift
  "$evtele" sweep --task two_link_arm/reach.toml --param delta_est --values 2 "$@" \
    --runs "$runs" --out "$out/$name" --no-progress "${extra[@]}" > "$out/$name.txt" 2>&1 \
    || echo "sweep $name exited $?" >&2
}
extra=("$@")
mkdir -p "$out"
sweep baseline
sweep initial_std --param noise.initial_std --values 1e-3,1e-2
sweep com --param robot.model --values "$here/docs/sensitivity/two_link_arm_com75.urdf"
sweep measurement_std --param noise.measurement_std --values 0.001,0.005,0.02
sweep kl_order --param triggers.divergence --values kl_reversed
sweep float_format --param wire.float_format --values float64
sweep replan --param control.replan_period_s --values 0.5,2.0
sweep integrator --param robot.integrator --values rk4
# what "increased by a factor 50" scales: the STD (the task file) or the variance (STD x sqrt 50)
sweep noise_scale --param noise.windows \
  --values '[{start_s = 6.0, end_s = 12.0, scale = 7.0710678, robot_knows = true}]'
# joint friction (viscous N m s/rad, Coulomb N m, smoothed within 0.01 rad/s): in the
# robot's plant only (the operator's and the estimator's models have none), then in all
sweep friction_plant_small --param friction.viscous --values 0.0001 \
  --param friction.coulomb --values 0.00005
sweep friction_plant --param friction.viscous --values 0.001,0.01 \
  --param friction.coulomb --values 0.0005,0.005
sweep friction_model_small --param friction.viscous --values 0.001 \
  --param friction.coulomb --values 0.0005 --param friction.in_model --values true
sweep friction_model --param friction.viscous --values 0.01 \
  --param friction.coulomb --values 0.005 --param friction.in_model --values true
# J_pi of the control trigger as an expectation over the predicted belief (sigma points)
sweep j_pi --param control.j_pi --values sigma_points
# the two choices that move the numbers, together
sweep kl_reversed_x_measurement --param triggers.divergence --values kl_reversed \
  --param noise.measurement_std --values 0.005,0.0075
