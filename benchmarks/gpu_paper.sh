#!/usr/bin/env bash
# The paper-scale runs on one GPU, one after another, for `gpu_warp.sh launch` to start in
# the background (each step appends "NAME rc RC wall S s" to $ROOT/done):
#   pipeline    the paper's whole experiment (intact gait, Table 2, detection), cold compile cache
#   physics     benchmarks/physics.py: the engines' convergence and what the MJCF's solver costs each
#   warm        the intact programs again on the filled cache (warm compilation)
#   upper       the upper bound of every amputation at a larger budget (issue 17)
#   repertoire  the IT&E-style repertoire and its recovery beside Table 2 (issue 15)
#   budget-P-G  Table 2 at population P, G generations, one run (issue 15's budget study)
# Usage: bash benchmarks/gpu_paper.sh ROOT [BACKEND]; EXTRA (e.g. "--quick --population 4") ends every
# command, for trying the chain at toy size on a CPU (REPERTOIRE_EXTRA: the repertoire step).
root=${1:?results root}; backend=${2:-mjx-warp}
export MJX_RECOVER_CACHE_DIR=$root/cache
mkdir -p "$root"
step() {  # step NAME ARGS...: one run of the package, its log in $root/NAME.log
  local name=$1; shift
  local s=$(date +%s)
  python3 -m mjx_recover.run --backend "$backend" --out "$root/$name" "$@" $EXTRA > "$root/$name.log" 2>&1
  echo "$name rc $? wall $(( $(date +%s) - s )) s" >> "$root/done"
}
step pipeline
s=$(date +%s); python3 benchmarks/physics.py --impls jax warp --cost-impls jax warp --batch ${PHYSICS_BATCH:-1000} \
  > "$root/physics.log" 2>&1; echo "physics rc $? wall $(( $(date +%s) - s )) s" >> "$root/done"
step warm --experiment intact --generations 10
step upper --experiment upper-bound --intact "$root/pipeline" --population 400 --generations 120 --recovery-runs 2
step repertoire --experiment repertoire --intact "$root/pipeline" $REPERTOIRE_EXTRA
for pg in "1000 100" "200 300" "4000 25"; do
  set -- $pg
  step "budget-$1-$2" --experiment table2 --intact "$root/pipeline" --population "$1" --generations "$2" --recovery-runs 1
done
echo "chain finished" >> "$root/done"
